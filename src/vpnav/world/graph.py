"""Navigation graphs in the MP3D connectivity schema, with cached all-pairs shortest paths."""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, shortest_path

from vpnav.errors import LONG_VALUE, VpnavError, shorten
from vpnav.fileio import read_json, safe_name, write_json
from vpnav.world.geometry import CAMERA_HEIGHT


@dataclass(init=False)
class NavGraph:
    """Viewpoints (camera positions, z-up metres) and the undirected edges an agent may traverse.

    `positions` are the camera centres (pose translation); `heights` the camera height above the floor.
    Only `included` viewpoints take part in edges, distances and episodes.
    """

    scan: str
    ids: list[str]
    positions: np.ndarray  # (N, 3) float64
    heights: np.ndarray  # (N,) float64
    adjacency: np.ndarray  # (N, N) bool, symmetric, "unobstructed"
    included: np.ndarray  # (N,) bool, all True unless given
    visible: np.ndarray  # (N, N) bool, the adjacency unless given
    index: dict[str, int] = field(repr=False)

    def __init__(self, scan: str, ids: list[str], positions: ArrayLike, heights: ArrayLike, adjacency: ArrayLike,
                 included: ArrayLike | None = None, visible: ArrayLike | None = None) -> None:
        n = len(ids)
        self.scan = scan
        self.ids = ids
        self.positions = np.asarray(positions, dtype=np.float64).reshape(n, 3)
        self.heights = np.asarray(heights, dtype=np.float64).reshape(n)
        self.adjacency = np.asarray(adjacency, dtype=bool).reshape(n, n)
        self.included = np.ones(n, bool) if included is None else np.asarray(included, bool)
        self.visible = self.adjacency.copy() if visible is None else np.asarray(visible, bool)
        self.index = {v: i for i, v in enumerate(ids)}

    def __len__(self) -> int:
        return len(self.ids)

    def idx(self, viewpoint: str) -> int:
        """Index of a viewpoint id; a VpnavError naming the scan when it is unknown."""
        try:
            return self.index[viewpoint]
        except KeyError:
            raise VpnavError(f"viewpoint {shorten(viewpoint)} is not in scan {self.scan}") from None

    def neighbors(self, i: int) -> np.ndarray:
        """Indices of the viewpoints reachable in one move from viewpoint index i."""
        return self._neighbor_lists[i]

    @functools.cached_property
    def _neighbor_lists(self) -> list[np.ndarray]:
        return [np.flatnonzero(row) for row in self.edge_mask]

    @functools.cached_property
    def edge_mask(self) -> np.ndarray:
        """Adjacency restricted to included viewpoints, symmetrised, no self loops."""
        inc = self.included
        m = (self.adjacency | self.adjacency.T) & inc[:, None] & inc[None, :]
        np.fill_diagonal(m, False)
        return m

    @functools.cached_property
    def edge_lengths(self) -> np.ndarray:
        """(N, N) Euclidean length of every edge, 0 where there is none."""
        diff = self.positions[:, None, :] - self.positions[None, :, :]
        return np.where(self.edge_mask, np.linalg.norm(diff, axis=-1), 0.0)

    @functools.cached_property
    def _shortest(self) -> tuple[np.ndarray, np.ndarray]:
        dist, pred = shortest_path(csr_matrix(self.edge_lengths), directed=False, return_predecessors=True)
        return dist, pred

    @property
    def distances(self) -> np.ndarray:
        """(N, N) shortest-path distances in metres (inf between disconnected viewpoints)."""
        return self._shortest[0]

    @property
    def predecessors(self) -> np.ndarray:
        """(N, N) predecessor matrix of the shortest paths (-9999 where none)."""
        return self._shortest[1]

    def shortest_path(self, i: int, j: int) -> list[int]:
        """Viewpoint indices of a shortest path from i to j, both included."""
        if not np.isfinite(self.distances[i, j]):
            raise VpnavError(f"no path between {self.ids[i]} and {self.ids[j]} in scan {self.scan}")
        path = [j]
        pred = self.predecessors[i]
        while path[-1] != i:
            path.append(int(pred[path[-1]]))
        return path[::-1]

    def num_components(self) -> int:
        """Connected components among included viewpoints."""
        inc = np.flatnonzero(self.included)
        sub = self.edge_mask[np.ix_(inc, inc)]
        return int(connected_components(csr_matrix(sub), directed=False)[0])

    def path_length(self, path: list[str]) -> float:
        """Summed edge lengths of a viewpoint path; a VpnavError if two consecutive ones are not joined."""
        idx = [self.idx(v) for v in path]
        total = 0.0
        for a, b in zip(idx[:-1], idx[1:], strict=False):
            if a != b and not self.edge_mask[a, b]:
                raise VpnavError(f"{self.ids[a]} and {self.ids[b]} are not connected in scan {self.scan}")
            total += float(self.edge_lengths[a, b])
        return total

    # --- MP3D connectivity schema -------------------------------------------------------------

    def to_mp3d(self) -> list[dict]:
        """The graph as the list of viewpoint records of `{scan}_connectivity.json`."""
        records = []
        for i, vp in enumerate(self.ids):
            x, y, z = (float(c) for c in self.positions[i])
            pose = [1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, y, 0.0, 0.0, 1.0, z, 0.0, 0.0, 0.0, 1.0]
            records.append(
                {
                    "image_id": vp,
                    "pose": pose,
                    "included": bool(self.included[i]),
                    "visible": [bool(b) for b in self.visible[i]],
                    "unobstructed": [bool(b) for b in self.adjacency[i]],
                    "height": float(self.heights[i]),
                }
            )
        return records

    @classmethod
    def from_mp3d(cls, scan: str, records: list) -> NavGraph:
        """Parse the records of an MP3D connectivity file, checking the schema."""
        if not isinstance(records, list) or not records:
            raise VpnavError(f"connectivity of scan {scan}: expected a non-empty JSON list of viewpoints")
        n = len(records)
        ids, positions, heights, included = [], np.zeros((n, 3)), np.zeros(n), np.zeros(n, bool)
        adjacency, visible = np.zeros((n, n), bool), np.zeros((n, n), bool)
        for i, r in enumerate(records):
            try:
                pose = r["pose"]
                if len(pose) != 16 or len(r["unobstructed"]) != n:
                    raise ValueError("pose must have 16 floats and unobstructed one flag per viewpoint")
                ids.append(str(r["image_id"]))
                positions[i] = [pose[3], pose[7], pose[11]]
                heights[i] = float(r.get("height", CAMERA_HEIGHT))
                included[i] = bool(r.get("included", True))
                adjacency[i] = np.asarray(r["unobstructed"], bool)
                visible[i] = np.asarray(r.get("visible", r["unobstructed"]), bool)
            except (KeyError, TypeError, ValueError) as e:
                raise VpnavError(f"connectivity of scan {scan}: viewpoint record {i} is malformed "
                                 f"({shorten(e, LONG_VALUE)})") from None
        return cls(scan, ids, positions, heights, adjacency, included, visible)


def connectivity_path(directory: str | os.PathLike, scan: str) -> Path:
    """`{directory}/{scan}_connectivity.json`; a VpnavError for a scan id that cannot name a file there."""
    return Path(directory) / f"{safe_name(scan, 'scan')}_connectivity.json"


def load_graph(directory: str | os.PathLike, scan: str) -> NavGraph:
    """Read `{directory}/{scan}_connectivity.json`."""
    path = connectivity_path(directory, scan)
    if not path.is_file():
        raise VpnavError(f"unknown scan {scan}: no {path}")
    return NavGraph.from_mp3d(scan, read_json(path, "connectivity file"))


def save_graph(graph: NavGraph, directory: str | os.PathLike) -> Path:
    """Write the graph as `{directory}/{scan}_connectivity.json` (atomically)."""
    path = connectivity_path(directory, graph.scan)
    write_json(path, graph.to_mp3d())
    return path


def list_scans(directory: str | os.PathLike) -> list[str]:
    """Scans with a connectivity file in `directory`, sorted."""
    suffix = "_connectivity.json"
    return sorted(p.name[: -len(suffix)] for p in Path(directory).glob(f"*{suffix}"))


class GraphSource(Protocol):
    """Where graphs are looked up by scan: a GraphStore, or a plain {scan: NavGraph} mapping."""

    def __getitem__(self, scan: str, /) -> NavGraph: ...


class GraphStore:
    """Loads each scan's graph once and keeps it (with its shortest paths) for reuse."""

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise VpnavError(f"connectivity directory not found: {self.directory}")
        self._graphs: dict[str, NavGraph] = {}

    def __getitem__(self, scan: str) -> NavGraph:
        if scan not in self._graphs:
            self._graphs[scan] = load_graph(self.directory, scan)
        return self._graphs[scan]

    def scans(self) -> list[str]:
        return list_scans(self.directory)
