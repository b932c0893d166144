"""The R2R evaluation metrics (Anderson et al. 2018) and nDTW / SDTW (Ilharco et al. 2019).

Defined as crates/vln-env defines them. Distances are shortest paths on the graph; with goal
`g` the reference path's last viewpoint and trajectory ``q_0 .. q_T``:

- TL: ``sum_t d(q_{t-1}, q_t)``; NE: ``d(q_T, g)``; OSR: ``min_t d(q_t, g) < 3``;
- SR: ``NE < 3`` (strict); SPL: ``SR * l / max(l, TL)``, `l` the start-to-goal distance;
- nDTW: ``exp(-DTW(R, Q) / (|R| * 3))``, consecutive repeats of Q collapsed; SDTW: ``SR * nDTW``.

Aggregates are plain means over episodes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Callable

from .episodes import R2rEpisode
from .graph import Connectivity, ScanGraph

#: The success threshold of R2R, metres.
SUCCESS_DISTANCE = 3.0
#: The metric keys, in the order vln-client prints them.
METRICS = ("tl", "ne", "osr", "sr", "spl", "ndtw", "sdtw")


@dataclass(frozen=True)
class EpisodeScore:
    """The metrics of one episode (OSR and SR are 0 or 1)."""

    tl: float
    ne: float
    osr: float
    sr: float
    spl: float
    ndtw: float
    sdtw: float


def dtw(n: int, m: int, cost: Callable[[int, int], float]) -> float:
    """DTW with steps (1,0), (0,1), (1,1) and cost ``cost(i, j)``."""
    prev = [math.inf] * (m + 1)
    prev[0] = 0.0
    for i in range(1, n + 1):
        cur = [math.inf] * (m + 1)
        for j in range(1, m + 1):
            cur[j] = cost(i - 1, j - 1) + min(prev[j], cur[j - 1], prev[j - 1])
        prev = cur
    return prev[m]


def ndtw(graph: ScanGraph, reference: Sequence[int], trajectory: Sequence[int]) -> float:
    """Normalised DTW between a reference and a trajectory (consecutive repeats collapsed)."""
    query = [v for k, v in enumerate(trajectory) if k == 0 or trajectory[k - 1] != v]
    if not reference or not query:
        return 0.0
    d = dtw(len(reference), len(query), lambda i, j: graph.distance(reference[i], query[j]))
    return math.exp(-d / (len(reference) * SUCCESS_DISTANCE))


def score_episode(graph: ScanGraph, reference: Sequence[int], trajectory: Sequence[int]) -> EpisodeScore:
    """Scores one trajectory (viewpoint indices) against a reference path."""
    if not reference:
        return EpisodeScore(0.0, math.inf, 0.0, 0.0, 0.0, 0.0, 0.0)
    start, goal = reference[0], reference[-1]
    walked = list(trajectory) or [start]
    tl = 0.0
    for a, b in zip(walked, walked[1:]):
        tl += graph.distance(a, b)
    ne = graph.distance(walked[-1], goal)
    oracle = min(graph.distance(v, goal) for v in walked)
    success = ne < SUCCESS_DISTANCE
    sr = 1.0 if success else 0.0
    osr = 1.0 if oracle < SUCCESS_DISTANCE else 0.0
    length = graph.distance(start, goal)
    if not success:
        spl = 0.0
    elif max(length, tl) > 0.0:
        spl = length / max(length, tl)
    else:
        spl = 1.0
    n = ndtw(graph, reference, walked)
    return EpisodeScore(tl, ne, osr, sr, spl, n, sr * n)


@dataclass(frozen=True)
class Summary:
    """Mean metrics over episodes (`episodes` of them); :meth:`as_dict` has the keys of
    ``vln-client score --json``.
    """

    tl: float
    ne: float
    osr: float
    sr: float
    spl: float
    ndtw: float
    sdtw: float
    episodes: int

    @classmethod
    def of(cls, scores: Sequence[EpisodeScore]) -> Summary:
        """Plain means (all zero for no episode)."""
        n = len(scores)
        means = {k: (sum(getattr(s, k) for s in scores) / n if n else 0.0) for k in METRICS}
        return cls(episodes=n, **means)

    def as_dict(self) -> dict:
        """``{"tl": .., "ne": .., "osr": .., "sr": .., "spl": .., "ndtw": .., "sdtw": .., "episodes": ..}``."""
        return asdict(self)


def score_trajectories(
    episodes: Sequence[R2rEpisode], connectivity: Connectivity, trajectories: Sequence[dict]
) -> tuple[Summary, list[tuple[str, EpisodeScore]]]:
    """Scores R2R submission entries (``{"instr_id", "trajectory": [[viewpoint, heading,
    elevation], ..]}``) the way the R2R evaluation does: each trajectory starts at its
    episode's start and moves only along edges; every episode needs one.
    """
    by_id: dict[str, dict] = {}
    for t in trajectories:
        if t["instr_id"] in by_id:
            raise ValueError(f"instr_id {t['instr_id']} has more than one trajectory")
        by_id[t["instr_id"]] = t
    missing = [e.instr_id for e in episodes if e.instr_id not in by_id]
    if missing:
        raise ValueError(
            f"{len(missing)} of {len(episodes)} episodes have no trajectory (e.g. {', '.join(missing[:5])})"
        )
    scores = []
    for ep in episodes:
        graph = connectivity[ep.scan]
        if ep.goal is None:
            raise ValueError(f"instr_id {ep.instr_id}: the episode has no goal; it cannot be scored offline")
        reference = []
        for vp in ep.path:
            i = graph.index_of(vp)
            if i is None:
                raise ValueError(f"instr_id {ep.instr_id}: reference viewpoint {vp!r} is not in scan {ep.scan!r}")
            reference.append(i)
        walked: list[int] = []
        for k, step in enumerate(by_id[ep.instr_id]["trajectory"]):
            v = graph.index_of(step[0])
            if v is None:
                raise ValueError(f"instr_id {ep.instr_id}: step {k}: viewpoint {step[0]!r} is not in scan {ep.scan!r}")
            if walked:
                if walked[-1] != v and not graph.has_edge(walked[-1], v):
                    raise ValueError(f"instr_id {ep.instr_id}: step {k}: moves to {step[0]!r}, which is not connected")
            elif step[0] != ep.start:
                raise ValueError(f"instr_id {ep.instr_id}: trajectory starts at {step[0]!r}, expected {ep.start!r}")
            walked.append(v)
        if not walked:
            raise ValueError(f"instr_id {ep.instr_id}: empty trajectory")
        scores.append((ep.instr_id, score_episode(graph, reference, walked)))
    return Summary.of([s for _, s in scores]), scores
