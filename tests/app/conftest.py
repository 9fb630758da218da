"""A one-scan VPN-Synth world (tiny_vpnet's), a tiny VPNet checkpoint and routes tapped on it, shared by the
tests of the tap-to-navigate page."""

from __future__ import annotations

import base64
import json

import cv2
import numpy as np
import pytest
from tiny_vpnet import TINY, build_world

from vpnav.data.episodes import Episode, load_episodes
from vpnav.data.maps import MapStore
from vpnav.models.vpnet import VPNet
from vpnav.train.checkpoint import save_checkpoint
from vpnav.train.config import TrainConfig


@pytest.fixture(scope="session")
def world(tmp_path_factory):
    return build_world(tmp_path_factory.mktemp("app") / "world")


@pytest.fixture(scope="session")
def ckpt(world, tmp_path_factory):
    """An untrained tiny VPNet over the world's 152-D features, prompts at 32 px, with the compass."""
    path = tmp_path_factory.mktemp("app_ckpt") / "best.pt"
    return save_checkpoint(path, {"config": TrainConfig(model=TINY, compass=True).to_dict(),
                                  "model": VPNet(TINY).state_dict(), "iteration": 0})


@pytest.fixture(scope="session")
def episode(world) -> Episode:
    """A val_unseen episode whose path stays on one floor."""
    node2pix = MapStore(world / "maps").node2pix
    for candidate in load_episodes(world / "R2R_val_unseen.json"):
        if len({node2pix[candidate.scan][v][2] for v in candidate.path}) == 1 and len(candidate.path) >= 4:
            return candidate
    raise AssertionError("the tiny world has no one-floor episode")


def taps_on(world, scan: str, viewpoints: list[str], offset: float = 1.5) -> list[dict]:
    """Taps a little beside the given viewpoints (they snap back to them)."""
    node2pix = MapStore(world / "maps").node2pix[scan]
    return [{"floor": node2pix[v][2], "u": node2pix[v][0][0] + offset, "v": node2pix[v][0][1] - offset}
            for v in viewpoints]


@pytest.fixture(scope="session")
def route_taps(world, episode) -> list[dict]:
    """Three taps along the episode's path: its start, a middle viewpoint and its goal."""
    path = episode.path
    return taps_on(world, episode.scan, [path[0], path[len(path) // 2], path[-1]])


def events(client, body: dict) -> list[dict]:
    """The events of a navigation request (POST /api/navigate, answered 200 with JSON lines)."""
    response = client.post("/api/navigate", json=body)
    assert response.status_code == 200, response.text
    assert response.headers["content-type"].startswith("application/x-ndjson")
    return [json.loads(line) for line in response.text.splitlines()]


def decode(data_url: str) -> np.ndarray:
    """RGB pixels of a base64 image data URL."""
    raw = base64.b64decode(data_url.split(",", 1)[1])
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
