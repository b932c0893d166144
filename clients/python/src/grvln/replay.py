"""Replaying an R2R episode set against a server and scoring it, as ``vln-client replay``
does: the client is the simulator (graphs and features here, decisions on the server), N
episodes run at once on one asyncio channel, each step is numbered and retried safely.
"""

from __future__ import annotations

import asyncio
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Optional

from . import aio
from ._requests import new_episode_id
from .r2r.episodes import R2rEpisode
from .r2r.features import FeatureTsv
from .r2r.graph import Connectivity
from .r2r.metrics import Summary, score_trajectories
from .r2r.sim import Walker


@dataclass
class ReplayOutcome:
    """What a replay produced: one trajectory per episode (in the set's order), their
    metrics, the steps taken, every step's latency (seconds), the wall time and the retries.
    """

    entries: list[dict]
    summary: Summary
    steps: int
    latencies: list[float]
    seconds: float
    retries: int

    def latency_ms(self) -> dict[str, float]:
        """Step latency percentiles (nearest rank), milliseconds: p50, p90, p99."""
        s = sorted(self.latencies)

        def pct(q: float) -> float:
            if not s:
                return 0.0
            rank = min(max(math.ceil((q / 100.0) * len(s)), 1), len(s))
            return s[rank - 1] * 1e3

        return {"p50": pct(50), "p90": pct(90), "p99": pct(99)}

    def as_json(self) -> dict:
        """The JSON line of ``replay --json``: vln-client's keys."""
        out: dict = self.summary.as_dict()
        out.update(steps=self.steps, step_latency_ms=self.latency_ms(), seconds=self.seconds)
        return out


async def run_episode(
    nav: aio.Navigator,
    connectivity: Connectivity,
    episode: R2rEpisode,
    features: Optional[FeatureTsv],
    max_steps: int,
) -> tuple[dict, list[float], int]:
    """Walks one episode: starts it, steps until STOP or `max_steps`, ends it. Returns its
    submission entry, step latencies and retries.
    """
    walker = Walker(connectivity, episode, features)
    latencies: list[float] = []
    ep = await nav.start_episode(episode.instruction, episode_id=new_episode_id(episode.instr_id))
    async with ep:
        while len(latencies) < max_steps:
            obs = walker.observe()
            t = time.perf_counter()
            result = await ep.step(**obs.step_kwargs())
            latencies.append(time.perf_counter() - t)
            if walker.apply(result.action):
                break
    return walker.entry(), latencies, ep.retries


async def replay(
    nav: aio.Navigator,
    connectivity: Connectivity,
    episodes: Sequence[R2rEpisode],
    *,
    features: Optional[FeatureTsv] = None,
    concurrency: int = 8,
    max_steps: int = 15,
) -> ReplayOutcome:
    """Replays `episodes` with `concurrency` in flight (observations by reference when
    `features` is None) and scores the trajectories.
    """
    started = time.perf_counter()
    results: list = [None] * len(episodes)
    queue = iter(range(len(episodes)))

    async def worker() -> None:
        for i in queue:
            results[i] = await run_episode(nav, connectivity, episodes[i], features, max_steps)

    await asyncio.gather(*(worker() for _ in range(max(1, min(concurrency, len(episodes))))))
    seconds = time.perf_counter() - started
    entries = [r[0] for r in results]
    latencies = [lat for r in results for lat in r[1]]
    summary, _ = score_trajectories(episodes, connectivity, entries)
    return ReplayOutcome(entries, summary, len(latencies), latencies, seconds, sum(r[2] for r in results))


def write_submission(path: str, entries: list[dict]) -> None:
    """Writes R2R submission JSON (``instr_id``, ``trajectory``); ``.gz`` compresses."""
    import gzip
    import json

    text = json.dumps(entries)
    if str(path).endswith(".gz"):
        with gzip.open(path, "wt", encoding="utf-8") as f:
            f.write(text)
    else:
        tmp = f"{path}.tmp{os.getpid()}"
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
