"""grvln.aio: the same API on asyncio; concurrent episodes answer as sync ones do."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

import grvln
import grvln.aio
from grvln.r2r import Connectivity, Walker, load_r2r

from conftest import CONNECTIVITY


def test_eight_concurrent_aio_episodes_equal_sync_ones(server, val_unseen):
    episodes = load_r2r(val_unseen)[::37][:8]
    conn = Connectivity.load_dir(CONNECTIVITY, {e.scan for e in episodes})

    def sync_run(e):
        w = Walker(conn, e)
        probs = []
        with nav.start_episode(e.instruction) as ep:
            while len(probs) < 15:
                r = ep.step(**w.observe().step_kwargs())
                probs.append(r.probabilities)
                if w.apply(r.action):
                    break
        return w.entry(), probs

    with grvln.Navigator(server.target) as nav:
        expected = [sync_run(e) for e in episodes]

    async def aio_run(anav, e):
        w = Walker(conn, e)
        probs = []
        async with await anav.start_episode(e.instruction) as ep:
            while len(probs) < 15:
                r = await ep.step(**w.observe().step_kwargs())
                probs.append(r.probabilities)
                if w.apply(r.action):
                    break
        assert ep.ended
        return w.entry(), probs

    async def main():
        async with grvln.aio.Navigator(server.target) as anav:
            return await asyncio.gather(*(aio_run(anav, e) for e in episodes))

    got = asyncio.run(main())
    for (entry_a, probs_a), (entry_b, probs_b) in zip(expected, got):
        assert entry_a == entry_b
        assert len(probs_a) == len(probs_b)
        for p, q in zip(probs_a, probs_b):
            np.testing.assert_array_equal(p, q)


def test_aio_errors_and_validation(server):
    async def main():
        async with grvln.aio.Navigator(server.target) as nav:
            info = await nav.model_info()
            ep = await nav.start_episode("go to the kitchen", episode_id="aio-dup")
            with pytest.raises(grvln.AlreadyExists):
                await nav.start_episode("go to the kitchen", episode_id="aio-dup")
            with pytest.raises(grvln.InvalidArgument, match="view_index"):
                await ep.step(
                    np.zeros((36, info.feature_size), np.float32),
                    heading=0.0,
                    elevation=0.0,
                    candidates=[{"view_index": 99, "heading": 0.0, "elevation": 0.0}],
                )
            r = await ep.step(
                np.zeros((36, info.feature_size), np.float32),
                heading=0.0,
                elevation=0.0,
                candidates=[],
                return_attention=True,
            )
            assert r.step == 1 and r.stop and r.language_attention is not None
            assert len(r.language_attention) == len(ep.token_ids)
            assert await ep.end() == 1
            with pytest.raises(grvln.NotFound):
                await ep.step(np.zeros((36, info.feature_size), np.float32), heading=0.0, elevation=0.0, candidates=[])

    asyncio.run(main())
