"""The policy registry: model.kind names the policy a config builds (the trainer's side: tests/train/test_loop.py)."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from vpnav.errors import VpnavError
from vpnav.models.policy import build_policy, device_of, policy_factory
from vpnav.models.vpnet import VPNetConfig
from vpnav.models.vpnet_policy import VPNetPolicy, vpnet_policy

TINY = VPNetConfig.preset("small", hidden=32, n_heads=2, image_size=32, prompt_layers=1, pano_layers=1,
                          graph_layers=1, local_layers=1, view_feature_dim=8)


def test_the_registry_builds_the_policy_model_kind_names(tmp_path):
    assert TINY.kind == "vpnet" and policy_factory("vpnet") is vpnet_policy
    policy = build_policy(TINY, seed=2)
    assert type(policy) is VPNetPolicy and device_of(policy) == torch.device("cpu")
    assert torch.equal(policy.stop_node, VPNetPolicy(TINY, seed=2).stop_node)
    with pytest.raises(VpnavError, match=r"unknown model.kind 'mlp' \(registered policies: vpnet\)"):
        build_policy(replace(TINY, kind="mlp"))
    with pytest.raises(VpnavError, match="no ViT checkpoint"):  # the pretrained part comes from a local folder
        build_policy(TINY, pretrained=str(tmp_path / "none"))
