"""Safe retries: a step whose reply was lost is retried with its number and not taken twice;
an episode whose replica was lost resumes from its resume token."""

from __future__ import annotations

import threading
import time

import numpy as np

import grvln
from grvln.r2r import Connectivity, Walker, load_r2r

from conftest import CONNECTIVITY
from helpers import Calls


def _episodes(val_unseen, n=3):
    eps = load_r2r(val_unseen)[:n]
    return eps, Connectivity.load_dir(CONNECTIVITY, {e.scan for e in eps})


def _walk(ep, walker, steps):
    results = []
    for _ in range(steps):
        obs = walker.observe()
        r = ep.step(**obs.step_kwargs())
        results.append(r)
        if walker.apply(r.action):
            break
    return results


def test_a_lost_reply_is_retried_and_the_step_taken_once(server, val_unseen):
    (episode, *_), conn = _episodes(val_unseen, 1)
    # The same episode without faults.
    with grvln.Navigator(server.target) as nav:
        with nav.start_episode(episode.instruction) as ep:
            clean = _walk(ep, Walker(conn, episode), 4)
    replayed_before = server.metric("vln_steps_replayed_total")
    calls = Calls(lose_step=2)
    with grvln.Navigator(server.target, interceptors=[calls], retry_backoff=0.01) as nav:
        ep = nav.start_episode(episode.instruction)
        faulty = _walk(ep, Walker(conn, episode), 4)
        assert calls.lost and ep.retries == 1
        # Step 2 went to the server twice; the second was answered from its record.
        assert calls.count("Step") == len(faulty) + 1
        assert server.metric("vln_steps_replayed_total") == replayed_before + 1
        assert ep.end() == len(faulty), "the server counted a step twice"
    assert [r.step for r in faulty] == list(range(1, len(faulty) + 1))
    for a, b in zip(clean, faulty):
        np.testing.assert_array_equal(a.probabilities, b.probabilities)
        assert a.action == b.action


def test_a_lost_replica_resumes_from_the_token(start_server, val_unseen, benchmark_dir):
    (episode, *_), conn = _episodes(val_unseen, 1)
    store = str(benchmark_dir / "features.f16.store")
    a = start_server("--features", store, "--resume-secret", "another-resume-secret-0123456789")
    with grvln.Navigator(a.target) as nav:
        with nav.start_episode(episode.instruction) as ep:
            clean = _walk(ep, Walker(conn, episode), 6)
    assert len(clean) >= 4, "the test wants an episode of at least 4 steps"
    with grvln.Navigator(a.target, retries=8, retry_backoff=0.1) as nav:
        ep = nav.start_episode(episode.instruction)
        walker = Walker(conn, episode)
        first = _walk(ep, walker, 2)
        a.kill()  # the replica and its sessions are gone; a new one comes up on the same port
        replacement = {}

        def restart():
            time.sleep(0.5)
            replacement["b"] = start_server(
                "--features", store, "--resume-secret", "another-resume-secret-0123456789", listen=a.addr
            )

        t = threading.Thread(target=restart)
        t.start()
        rest = _walk(ep, walker, len(clean) - 2)
        t.join()
        b = replacement["b"]
        assert ep.retries >= 2  # at least one unreachable try, and the resume
        assert b.metric("vln_sessions_restored_total") == 1
        assert ep.end() == len(clean)
    got = first + rest
    assert [r.step for r in got] == list(range(1, len(clean) + 1))
    for x, y in zip(clean, got):
        np.testing.assert_array_equal(x.probabilities, y.probabilities)


def test_resume_episode_continues_on_another_replica(server, start_server, val_unseen, benchmark_dir):
    (episode, *_), conn = _episodes(val_unseen, 1)
    other = start_server(
        "--features", str(benchmark_dir / "features.f16.store"), "--resume-secret", "a-test-resume-secret-of-32-bytes"
    )
    with grvln.Navigator(server.target) as nav:
        with nav.start_episode(episode.instruction) as ep:
            clean = _walk(ep, Walker(conn, episode), 4)
        assert len(clean) == 4, "the test wants an episode of at least 4 steps"
        walker = Walker(conn, episode)
        ep = nav.start_episode(episode.instruction)
        first = _walk(ep, walker, 2)
        token = first[-1].resume_token
        assert token and token == ep.resume_token
    with grvln.Navigator(other.target) as nav2:
        resumed = nav2.resume_episode(token)
        assert resumed.id == ep.id and resumed.resumed_steps == 2 and resumed.steps == 2
        rest = _walk(resumed, walker, len(clean) - 2)
        assert [r.step for r in rest] == list(range(3, len(clean) + 1))
        for x, y in zip(clean[2:], rest):
            np.testing.assert_array_equal(x.probabilities, y.probabilities)
        assert resumed.end() == len(clean)
