"""R2R episode files (``.json`` or ``.json.gz``): one :class:`R2rEpisode` per instruction,
with the instruction id ``<path_id>_<k>`` the R2R evaluation uses.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Optional

from .graph import Connectivity, PathLike, read_text


@dataclass(frozen=True)
class R2rEpisode:
    """One instruction to follow along an R2R path."""

    instr_id: str
    path_id: int
    scan: str
    path: tuple[str, ...]
    heading: float
    instruction: str
    distance: Optional[float] = None

    @property
    def start(self) -> str:
        """The start viewpoint id."""
        return self.path[0]

    @property
    def goal(self) -> Optional[str]:
        """The goal viewpoint id (None for test-style entries that give only the start)."""
        return self.path[-1] if len(self.path) >= 2 else None


def parse_r2r(text: str, name: str = "R2R file", connectivity: Optional[Connectivity] = None) -> list[R2rEpisode]:
    """Parses an R2R document; with `connectivity`, checks every path as vln-env does (scan
    loaded, viewpoints included, consecutive ones joined by an edge).
    """
    entries = json.loads(text)
    if not isinstance(entries, list):
        raise ValueError(f"{name}: expected a JSON list of paths")
    seen: set[int] = set()
    episodes = []
    for i, e in enumerate(entries):
        try:
            path_id = int(e["path_id"])
            scan, path, heading, instructions = e["scan"], list(e["path"]), float(e["heading"]), e["instructions"]
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{name}: entry {i}: malformed ({err!r})") from None

        def bad(msg: str, path_id: int = path_id) -> ValueError:
            return ValueError(f"{name}: path_id {path_id}: {msg}")

        if path_id in seen:
            raise bad("path_id appears more than once")
        seen.add(path_id)
        if not path:
            raise bad("empty path (expected at least the start viewpoint)")
        if not math.isfinite(heading):
            raise bad(f"heading {heading} is not finite")
        if not instructions:
            raise bad("no instructions")
        distance = e.get("distance")
        for k, instruction in enumerate(instructions):
            episodes.append(
                R2rEpisode(
                    instr_id=f"{path_id}_{k}",
                    path_id=path_id,
                    scan=scan,
                    path=tuple(path),
                    heading=heading,
                    instruction=instruction,
                    distance=None if distance is None else float(distance),
                )
            )
    if connectivity is not None:
        check_paths(episodes, connectivity, name)
    return episodes


def check_paths(episodes: list[R2rEpisode], connectivity: Connectivity, name: str = "R2R file") -> None:
    """Checks every path against the graphs as vln-env does: scan loaded, viewpoints
    included, consecutive ones joined by an edge (once per path, not per instruction).
    """
    checked: set[int] = set()
    for e in episodes:
        if e.path_id in checked:
            continue
        checked.add(e.path_id)

        def bad(msg: str, path_id: int = e.path_id) -> ValueError:
            return ValueError(f"{name}: path_id {path_id}: {msg}")

        if e.scan not in connectivity:
            raise bad(f"scan {e.scan!r} is not loaded")
        g = connectivity[e.scan]
        prev = None
        for vp in e.path:
            v = g.index_of(vp)
            if v is None:
                raise bad(f"viewpoint {vp!r} is not an included viewpoint of scan {e.scan!r}")
            if prev is not None and prev != v and not g.has_edge(prev, v):
                raise bad(f"viewpoints {g.viewpoints[prev].id!r} and {vp!r} are not connected")
            prev = v


def load_r2r(path: PathLike, connectivity: Optional[Connectivity] = None) -> list[R2rEpisode]:
    """Loads an R2R file (``.json`` or ``.json.gz``; a missing ``x.json`` falls back to
    ``x.json.gz``), checked against `connectivity` when given.
    """
    return parse_r2r(read_text(path), str(path), connectivity)


def scans_of(episodes: list[R2rEpisode]) -> list[str]:
    """The scans the episodes walk in, sorted."""
    return sorted({e.scan for e in episodes})
