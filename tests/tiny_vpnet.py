"""A one-scene VPN-Synth world and a tiny VPNet config, shared by the VPNet agent and policy tests."""

from __future__ import annotations

from pathlib import Path

from vpnav.data.episodes import Episode, load_episodes
from vpnav.data.features import FeatureStore
from vpnav.data.maps import MapStore
from vpnav.data.prompts import DrawnPrompts
from vpnav.env.discrete import DiscreteEnv
from vpnav.experiments.synth import SynthConfig, build_synth
from vpnav.models.vpnet import VPNetConfig
from vpnav.world.graph import GraphStore

WORLD = dict(seed=5, train_scenes=1, val_unseen_scenes=1, test_scenes=0, aug_out_scenes=0, view_size=16,
             episodes_per_scene={"train": 2, "val_seen": 2, "val_unseen": 6, "test": 0, "aug_in": 0, "aug_out": 0})
TINY = VPNetConfig.preset("small", hidden=32, n_heads=2, dropout=0.0, image_size=32, prompt_layers=1, pano_layers=1,
                          graph_layers=1, local_layers=1, view_feature_dim=152)


def build_world(out: Path) -> Path:
    build_synth(out, SynthConfig(**WORLD), workers=1)
    return out


def make_env(world: Path, size: int = 32, **options) -> tuple[DiscreteEnv, list[Episode]]:
    graphs = GraphStore(world / "connectivity")
    env = DiscreteEnv(graphs, FeatureStore(world / "features.h5"), DrawnPrompts(MapStore(world / "maps"), "e", size),
                      **options)
    return env, load_episodes(world / "R2R_val_unseen.json")
