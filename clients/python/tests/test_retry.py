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


def _redis(tmp_path):
    """A redis-server of the test's own on a free port (no persistence); skipped without
    one, failed under CI (which installs it)."""
    import os
    import shutil
    import socket
    import subprocess

    import pytest

    exe = shutil.which("redis-server") or next(iter(p for p in ["/usr/bin/redis-server"] if os.path.exists(p)), None)
    if exe is None:
        message = "needs redis-server (apt-get install redis-server)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        [exe, "--bind", "127.0.0.1", "--port", str(port), "--save", "", "--appendonly", "no", "--dir", str(tmp_path)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    for _ in range(100):
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return proc, port
        except OSError:
            time.sleep(0.05)
    proc.kill()
    raise RuntimeError("redis-server did not start")


def _flushall(port: int) -> None:
    import socket

    with socket.create_connection(("127.0.0.1", port), timeout=2) as s:
        s.sendall(b"*1\r\n$8\r\nFLUSHALL\r\n")
        assert s.recv(16).startswith(b"+OK")


def test_a_wiped_store_loses_no_episode_when_the_servers_have_a_resume_secret(
    start_server, val_unseen, benchmark_dir, tmp_path
):
    import pytest

    episodes, conn = _episodes(val_unseen, 3)
    redis, port = _redis(tmp_path)
    try:
        flags = [
            "--features",
            str(benchmark_dir / "features.f16.store"),
            "--session-store",
            f"redis://127.0.0.1:{port}",
        ]
        secret = ["--resume-secret", "a-third-resume-secret-0123456789"]
        a = start_server(*flags, *secret)
        with grvln.Navigator(a.target) as nav:
            clean = []
            for e in episodes:
                with nav.start_episode(e.instruction) as ep:
                    clean.append(_walk(ep, Walker(conn, e), 5))
        assert all(len(c) >= 3 for c in clean)
        for tokens in (secret, []):
            a = start_server(*flags, *tokens)
            with grvln.Navigator(a.target) as nav:
                walks = [(nav.start_episode(e.instruction), Walker(conn, e)) for e in episodes]
                first = [_walk(ep, w, 2) for ep, w in walks]
                _flushall(port)  # the store loses every record ...
                a.kill()  # ... and the replica that held the episodes is lost between two steps
                start_server(*flags, *tokens, listen=a.addr)
                if not tokens:
                    # Nothing is left to continue from: the replacement never knew the episode.
                    ep, w = walks[0]
                    with pytest.raises(grvln.NotFound, match="no such episode"):
                        _walk(ep, w, 1)
                    continue
                for (ep, w), done, expected in zip(walks, first, clean):
                    got = done + _walk(ep, w, len(expected) - 2)
                    assert [r.step for r in got] == list(range(1, len(expected) + 1))
                    for x, y in zip(got, expected):
                        np.testing.assert_array_equal(x.probabilities, y.probabilities)
                    assert ep.end() == len(expected)
    finally:
        redis.kill()
        redis.wait()
