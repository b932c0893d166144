"""A small R2R simulator: where the agent stands, what it sees (the panorama and the
navigable candidates) and where an action takes it, with exactly vln-client's geometry
(crates/vln-env ``panorama.rs``): a candidate's view is the discretised view nearest its
direction, its heading is relative to the agent's, and candidates are sorted by viewpoint id.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..types import Candidate
from .episodes import R2rEpisode
from .features import FeatureTsv
from .graph import Connectivity, ScanGraph, heading_elevation, normalize_angle, rem_euclid

VIEWS = 36
VIEWS_PER_LEVEL = 12
#: 30 degrees between neighbouring views.
VIEW_STEP = math.pi / 6.0


def _round_half_away(x: float) -> float:
    """Rust's ``f64::round``: halves away from zero (Python's round() halves to even)."""
    f = math.floor(abs(x))
    r = f + 1.0 if abs(x) - f >= 0.5 else f
    return math.copysign(r, x)


def view_heading(view: int) -> float:
    """Absolute heading of a view: ``(view % 12) * 30`` degrees, radians."""
    return (view % VIEWS_PER_LEVEL) * VIEW_STEP


def view_elevation(view: int) -> float:
    """Elevation of a view: -30, 0, +30 degrees for level 0, 1, 2, radians."""
    return (min(view // VIEWS_PER_LEVEL, 2) - 1.0) * VIEW_STEP


def closest_view(abs_heading: float, elevation: float) -> int:
    """The view whose centre is nearest the direction: heading rounded to 30 degrees,
    elevation to the nearest of the three levels.
    """
    h = rem_euclid(abs_heading, 2.0 * math.pi)
    k = int(_round_half_away(h / VIEW_STEP)) % VIEWS_PER_LEVEL
    if math.isfinite(elevation):
        level = int(min(max(_round_half_away(elevation / VIEW_STEP) + 1.0, 0.0), 2.0))
    else:
        level = 1
    return level * VIEWS_PER_LEVEL + k


@dataclass(frozen=True)
class NavigableLocation:
    """A neighbour seen from the agent's viewpoint (what Matterport3DSimulator calls a
    navigable location), with its index in the scan graph and the edge length.
    """

    index: int
    viewpoint_id: str
    view_index: int
    heading: float
    elevation: float
    distance: float

    def candidate(self) -> Candidate:
        """The candidate a Step sends for it."""
        return Candidate(self.view_index, self.heading, self.elevation, self.viewpoint_id)


def _directions(graph: ScanGraph, at: int) -> list[tuple[int, str, float, float, int, float]]:
    """The neighbours of `at` as (index, id, absolute heading, elevation, view, edge length),
    sorted by id: everything about them but the agent's heading, computed once per viewpoint.
    """
    cached = graph._directions.get(at)
    if cached is None:
        here = graph.viewpoints[at].position
        cached = []
        for j, distance in graph.adjacency[at]:
            vp = graph.viewpoints[j]
            abs_heading, elevation = heading_elevation(here, vp.position)
            cached.append((j, vp.id, abs_heading, elevation, closest_view(abs_heading, elevation), distance))
        cached.sort(key=lambda d: d[1])
        graph._directions[at] = cached
    return cached


def navigable(graph: ScanGraph, at: int, agent_heading: float) -> list[NavigableLocation]:
    """Every neighbour of viewpoint `at` (sorted by viewpoint id), relative to the agent's
    absolute heading (radians).
    """
    return [
        NavigableLocation(j, vp, view, normalize_angle(abs_heading - agent_heading), elevation, distance)
        for j, vp, abs_heading, elevation, view, distance in _directions(graph, at)
    ]


@dataclass
class Observation:
    """What the agent sees: the panorama (or its reference), its heading and elevation, and
    the candidates; :meth:`step_kwargs` gives :meth:`grvln.Episode.step`'s arguments.
    """

    scan: str
    viewpoint_id: str
    heading: float
    elevation: float
    navigable: list[NavigableLocation]
    features: Optional[np.ndarray] = None

    @property
    def candidates(self) -> list[Candidate]:
        """The candidates in the order the server scores them."""
        return [n.candidate() for n in self.navigable]

    def step_kwargs(self) -> dict:
        """Keyword arguments of ``Episode.step``: by value when the walker has features,
        else by reference.
        """
        kwargs: dict = {"heading": self.heading, "elevation": self.elevation, "candidates": self.candidates}
        if self.features is not None:
            kwargs["features"] = self.features
        else:
            kwargs["viewpoint"] = (self.scan, self.viewpoint_id)
        return kwargs


@dataclass
class Walker:
    """One agent walking one episode: :meth:`observe`, send it, :meth:`apply` the answer.

    Without `features` the observations go by reference (the server's feature store).
    """

    connectivity: Connectivity
    episode: R2rEpisode
    features: Optional[FeatureTsv] = None
    at: int = field(init=False)
    heading: float = field(init=False)
    elevation: float = field(init=False, default=0.0)
    stopped: bool = field(init=False, default=False)
    trajectory: list[tuple[str, float, float]] = field(init=False)
    _last: Optional[list[NavigableLocation]] = field(init=False, default=None)

    def __post_init__(self) -> None:
        graph = self.graph
        at = graph.index_of(self.episode.start)
        if at is None:
            raise ValueError(
                f"episode {self.episode.instr_id}: start viewpoint {self.episode.start} "
                f"is not in scan {self.episode.scan}"
            )
        self.at = at
        self.heading = rem_euclid(self.episode.heading, 2.0 * math.pi)
        self.trajectory = [(self.episode.start, self.heading, 0.0)]

    @property
    def graph(self) -> ScanGraph:
        """The episode's scan graph."""
        return self.connectivity[self.episode.scan]

    @property
    def viewpoint_id(self) -> str:
        """Where the agent stands."""
        return self.graph.viewpoints[self.at].id

    def observe(self) -> Observation:
        """What the agent sees now (remembers the candidates for :meth:`apply`)."""
        self._last = navigable(self.graph, self.at, self.heading)
        vp = self.viewpoint_id
        feats = self.features.get(self.episode.scan, vp) if self.features is not None else None
        return Observation(self.episode.scan, vp, self.heading, self.elevation, self._last, feats)

    def apply(self, action: int) -> bool:
        """Moves to candidate `action` of the last observation, facing it, or stops when
        `action` equals the number of candidates. Returns True on STOP.
        """
        if self.stopped:
            raise ValueError("the agent has already stopped")
        if self._last is None:
            raise ValueError("apply() before observe()")
        if action == len(self._last):
            self.stopped = True
            return True
        if not 0 <= action < len(self._last):
            raise ValueError(f"action {action} is out of range: {len(self._last)} candidates + STOP")
        c = self._last[action]
        self.heading = rem_euclid(self.heading + c.heading, 2.0 * math.pi)
        self.elevation = 0.0
        self.at = c.index
        self.trajectory.append((c.viewpoint_id, self.heading, self.elevation))
        return False

    def entry(self) -> dict:
        """The walked trajectory in R2R submission form."""
        return {"instr_id": self.episode.instr_id, "trajectory": [list(t) for t in self.trajectory]}
