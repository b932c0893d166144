"""Matterport3D navigation graphs: ``<scan>_connectivity.json[.gz]``, shortest paths and the
simulator's angles, computed exactly as crates/vln-env does (same viewpoint order, same
Dijkstra ties, same floating-point operations), so distances agree to the bit.
"""

from __future__ import annotations

import gzip
import heapq
import json
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

PathLike = Union[str, "os.PathLike[str]"]

_SUFFIX = "_connectivity.json"
#: The largest coordinate a viewpoint may have, in metres (as vln-env).
MAX_COORDINATE = 1e9


def read_text(path: PathLike) -> str:
    """Reads a UTF-8 file, gunzipping a ``.gz`` one; a missing ``x`` falls back to ``x.gz``."""
    p = Path(path)
    if not p.exists() and Path(f"{p}.gz").exists():
        p = Path(f"{p}.gz")
    if p.suffix == ".gz":
        with gzip.open(p, "rt", encoding="utf-8") as f:
            return f.read()
    return p.read_text(encoding="utf-8")


@dataclass(frozen=True)
class Viewpoint:
    """An included viewpoint: its id and camera position in metres."""

    id: str
    position: tuple[float, float, float]


class ScanGraph:
    """The navigation graph of one scan: included viewpoints (in file order) and undirected
    edges weighted by 3-D distance; shortest-path rows computed on first use.
    """

    def __init__(self, scan: str, viewpoints: list[Viewpoint], adjacency: list[list[tuple[int, float]]]) -> None:
        self.scan = scan
        self.viewpoints = viewpoints
        self.index = {v.id: i for i, v in enumerate(viewpoints)}
        self.adjacency = adjacency
        self._rows: dict[int, tuple[list[float], list[int]]] = {}
        # per viewpoint, its neighbours' directions (filled by grvln.r2r.sim)
        self._directions: dict[int, list[tuple[int, str, float, float, int, float]]] = {}

    @classmethod
    def from_json(cls, scan: str, text: str) -> ScanGraph:
        """Parses a connectivity document: a viewpoint is kept when ``included``; ``i`` and
        ``j`` are joined when both are included and either lists the other as unobstructed.
        """
        raw = json.loads(text)
        if not isinstance(raw, list):
            raise ValueError(f"connectivity of scan {scan!r}: expected a list of viewpoints")
        n_raw = len(raw)
        to_idx = [-1] * n_raw
        viewpoints: list[Viewpoint] = []
        for r, node in enumerate(raw):
            if len(node["unobstructed"]) != n_raw:
                raise ValueError(
                    f"scan {scan!r}: viewpoint {node['image_id']!r}: 'unobstructed' has "
                    f"{len(node['unobstructed'])} entries, expected {n_raw}"
                )
            pose = node["pose"]
            if len(pose) != 16:
                raise ValueError(
                    f"scan {scan!r}: viewpoint {node['image_id']!r}: 'pose' has {len(pose)} entries, expected 16"
                )
            if not node["included"]:
                continue
            pos = (float(pose[3]), float(pose[7]), float(pose[11]))
            if any(abs(c) > MAX_COORDINATE for c in pos):
                raise ValueError(f"scan {scan!r}: viewpoint {node['image_id']!r}: position {pos} is out of range")
            to_idx[r] = len(viewpoints)
            viewpoints.append(Viewpoint(node["image_id"], pos))
        if len({v.id for v in viewpoints}) != len(viewpoints):
            raise ValueError(f"scan {scan!r}: a viewpoint id appears twice")
        adjacency: list[list[tuple[int, float]]] = [[] for _ in viewpoints]
        for r, node in enumerate(raw):
            a = to_idx[r]
            if a < 0:
                continue
            for s, open_ in enumerate(node["unobstructed"]):
                b = to_idx[s]
                if not open_ or b < 0 or b == a:
                    continue
                d = _euclid(viewpoints[a].position, viewpoints[b].position)
                adjacency[a].append((b, d))
                adjacency[b].append((a, d))
        for k, edges in enumerate(adjacency):
            # sorted by neighbour, the first entry of each kept (as Rust's stable sort + dedup)
            edges.sort(key=lambda e: e[0])
            adjacency[k] = [e for i, e in enumerate(edges) if i == 0 or edges[i - 1][0] != e[0]]
        return cls(scan, viewpoints, adjacency)

    def __len__(self) -> int:
        return len(self.viewpoints)

    def index_of(self, viewpoint_id: str) -> Optional[int]:
        """The index of a viewpoint id, or None when it is not an included viewpoint."""
        return self.index.get(viewpoint_id)

    def has_edge(self, a: int, b: int) -> bool:
        """True when `a` and `b` are joined by an edge."""
        return any(j == b for j, _ in self.adjacency[a])

    def distance(self, a: int, b: int) -> float:
        """Shortest-path distance in metres (inf when unreachable)."""
        if a == b:
            return 0.0
        return self._row(b)[0][a]

    def shortest_path(self, a: int, b: int) -> Optional[list[int]]:
        """A shortest path from `a` to `b` (indices), None when unreachable."""
        dist, parent = self._row(b)
        if not math.isfinite(dist[a]):
            return None
        path = [a]
        while path[-1] != b:
            path.append(parent[path[-1]])
        return path

    def _row(self, source: int) -> tuple[list[float], list[int]]:
        row = self._rows.get(source)
        if row is None:
            row = self._rows[source] = self._dijkstra(source)
        return row

    def _dijkstra(self, source: int) -> tuple[list[float], list[int]]:
        n = len(self.viewpoints)
        dist = [math.inf] * n
        parent = [-1] * n
        done = [False] * n
        dist[source] = 0.0
        heap = [(0.0, source)]  # min distance, then min index: vln-env's order
        while heap:
            d, v = heapq.heappop(heap)
            if done[v]:
                continue
            done[v] = True
            for w, length in self.adjacency[v]:
                nd = d + length
                if nd < dist[w]:
                    dist[w] = nd
                    parent[w] = v
                    heapq.heappush(heap, (nd, w))
        return dist, parent


def _euclid(a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
    dx, dy, dz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    return math.sqrt(dx * dx + dy * dy + dz * dz)


def heading_elevation(frm: tuple[float, float, float], to: tuple[float, float, float]) -> tuple[float, float]:
    """Heading and elevation (radians) from `frm` to `to` in the Matterport3D convention:
    heading 0 along +y, growing toward +x, in [0, 2pi); elevation up positive.
    """
    dx, dy, dz = to[0] - frm[0], to[1] - frm[1], to[2] - frm[2]
    heading = math.atan2(dx, dy)
    if heading < 0.0:
        heading += 2.0 * math.pi
    if heading >= 2.0 * math.pi:
        heading -= 2.0 * math.pi
    elevation = math.atan2(dz, math.sqrt(dx * dx + dy * dy))
    return heading, elevation


def rem_euclid(a: float, m: float) -> float:
    """``a mod m`` in [0, m) for m > 0 (Rust's ``f64::rem_euclid``)."""
    r = math.fmod(a, m)
    return r + m if r < 0.0 else r


def normalize_angle(a: float) -> float:
    """Wraps an angle to (-pi, pi]."""
    if not math.isfinite(a):
        return a
    r = rem_euclid(a, 2.0 * math.pi)
    if r > math.pi:
        r -= 2.0 * math.pi
    return r


class Connectivity:
    """The graphs of many scans, keyed by scan id."""

    def __init__(self, graphs: dict[str, ScanGraph]) -> None:
        self.graphs = graphs

    @classmethod
    def load_dir(cls, directory: PathLike, scans: Optional[Iterable[str]] = None) -> Connectivity:
        """Loads ``<scan>_connectivity.json`` (or ``.json.gz``) files of `directory`: every
        one, or only `scans`.
        """
        d = Path(directory)
        if not d.is_dir():
            raise FileNotFoundError(f"connectivity: {d} is not a folder")
        found = set()
        for p in d.iterdir():
            stem = p.name[:-3] if p.name.endswith(".gz") else p.name
            if stem.endswith(_SUFFIX):
                found.add(stem[: -len(_SUFFIX)])
        wanted = sorted(found if scans is None else set(scans))
        if not wanted:
            raise FileNotFoundError(f"connectivity: no <scan>{_SUFFIX}[.gz] files in {d}")
        missing = [s for s in wanted if s not in found]
        if missing:
            raise FileNotFoundError(f"connectivity: no graph for scan(s) {', '.join(missing[:5])} in {d}")
        return cls({s: ScanGraph.from_json(s, read_text(d / f"{s}{_SUFFIX}")) for s in wanted})

    def __getitem__(self, scan: str) -> ScanGraph:
        try:
            return self.graphs[scan]
        except KeyError:
            raise KeyError(f"scan {scan!r} is not among the {len(self.graphs)} loaded graphs") from None

    def __contains__(self, scan: object) -> bool:
        return scan in self.graphs
