"""Every exception class from real server answers; bad input refused before any call; a
rejected step leaves the episode as it was."""

from __future__ import annotations

import socket

import numpy as np
import pytest

import grvln
from grvln._proto import navigator_pb2 as pb
from grvln._proto import navigator_pb2_grpc as pb_grpc

from helpers import Calls, panorama

INSTRUCTION = "walk past the sofa and stop at the door"
CANDS = [grvln.Candidate(13, 0.5, 0.0, "a"), {"view_index": 20, "heading": -1.0, "elevation": 0.1, "viewpoint_id": "b"}]


def test_bad_input_is_refused_before_any_call_and_leaves_the_episode_as_it_was(server):
    calls = Calls()
    with grvln.Navigator(server.target, interceptors=[calls]) as nav:
        dim = nav.model_info().feature_size
        good = panorama(dim)
        with nav.start_episode(INSTRUCTION) as ep:
            bad_inputs = [
                (dict(features=good[:, :-1]), f"features: expected shape (36, {dim})"),
                (dict(features=good.reshape(-1)[:-1]), "features: expected shape"),
                (dict(features=np.where(np.arange(36 * dim).reshape(36, dim) == 5, np.nan, good)), "NaN or infinite"),
                (dict(features=np.full((36, dim), np.inf)), "NaN or infinite"),
                (dict(features=good.astype(np.complex64)), "features: expected a float array"),
                (dict(features=good, candidates=[grvln.Candidate(36, 0.0, 0.0)]), "candidates[0].view_index"),
                (dict(features=good, candidates=None), "candidates: expected a list"),
                (dict(features=good, candidates=[{"view_index": 1}]), "candidates[0]: missing heading, elevation"),
                (dict(features=good, heading=float("nan")), "heading: expected a finite number"),
                (dict(features=good, viewpoint=("s", "v")), "give one of the two"),
                (dict(), "features: required"),
                (dict(viewpoint=("only-scan",)), "viewpoint: expected (scan, viewpoint_id)"),
            ]
            before = calls.count("Step")
            for kwargs, message in bad_inputs:
                args = {"heading": 0.25, "elevation": 0.0, "candidates": CANDS, **kwargs}
                with pytest.raises(grvln.InvalidArgument) as e:
                    ep.step(**args)
                assert message in e.value.message, e.value.message
            assert calls.count("Step") == before, "a refused step was sent"
            # A step the server rejects (a viewpoint its store lacks) is not counted either.
            with pytest.raises(grvln.NotFound):
                ep.step(heading=0.25, elevation=0.0, candidates=CANDS, viewpoint=("no-such-scan", "vp"))
            assert ep.steps == 0
            # float64 and (36*D,) features are accepted and converted.
            first = ep.step(good.astype(np.float64).reshape(-1), heading=0.25, elevation=0.0, candidates=CANDS)
            assert first.step == 1 and ep.steps == 1
        # The same first step on a fresh episode gives the same answer: nothing leaked.
        with nav.start_episode(INSTRUCTION) as fresh:
            again = fresh.step(good, heading=0.25, elevation=0.0, candidates=CANDS)
        np.testing.assert_array_equal(first.probabilities, again.probabilities)
        assert len(first.probabilities) == len(CANDS) + 1
        assert first.probabilities.dtype == np.float32


def test_start_episode_input_is_checked_on_both_sides(server):
    with grvln.Navigator(server.target) as nav:
        with pytest.raises(grvln.InvalidArgument, match="instruction"):
            nav.start_episode("   ")
        with pytest.raises(grvln.InvalidArgument, match="episode_id"):
            nav.start_episode(INSTRUCTION, episode_id="has space")
        # The server's own check: at most 128 bytes.
        with pytest.raises(grvln.InvalidArgument) as e:
            nav.start_episode(INSTRUCTION, episode_id="x" * 200)
        assert e.value.code.name == "INVALID_ARGUMENT" and "episode_id" in e.value.message
        # token ids outside the vocabulary: refused by the server, naming the field
        vocab = nav.model_info().vocab_size
        with pytest.raises(grvln.InvalidArgument, match="token"):
            nav.start_episode(token_ids=[101, vocab + 5, 102])


def test_not_found_already_exists_and_ended_episodes(server):
    with grvln.Navigator(server.target) as nav:
        dim = nav.model_info().feature_size
        ep = nav.start_episode(INSTRUCTION, episode_id="py-dup-1")
        with pytest.raises(grvln.AlreadyExists):
            nav.start_episode(INSTRUCTION, episode_id="py-dup-1")
        # Ended elsewhere (another client's EndEpisode): the server answers NOT_FOUND.
        import grpc

        with grpc.insecure_channel(server.target) as ch:
            pb_grpc.NavigatorStub(ch).EndEpisode(pb.EndEpisodeRequest(episode_id=ep.id))
        with pytest.raises(grvln.NotFound) as e:
            ep.step(panorama(dim), heading=0.0, elevation=0.0, candidates=[])
        assert ep.id in e.value.message
        # Ended here: NotFound without a call.
        ep2 = nav.start_episode(INSTRUCTION)
        assert ep2.end() == 0
        assert ep2.end() == 0  # ending again does nothing
        with pytest.raises(grvln.NotFound, match="has ended"):
            ep2.step(panorama(dim), heading=0.0, elevation=0.0, candidates=[])


def test_failed_precondition_resource_exhausted(start_server):
    s = start_server("--max-sessions", "1", "--max-steps", "1")
    with grvln.Navigator(s.target) as nav:
        dim = nav.model_info().feature_size
        ep = nav.start_episode(INSTRUCTION)
        with pytest.raises(grvln.ResourceExhausted):
            nav.start_episode(INSTRUCTION)
        ep.step(panorama(dim), heading=0.0, elevation=0.0, candidates=[])
        with pytest.raises(grvln.FailedPrecondition, match="limit"):
            ep.step(panorama(dim), heading=0.0, elevation=0.0, candidates=[])
        # no feature store on this server: by reference is a precondition failure
        with pytest.raises(grvln.FailedPrecondition):
            ep.step(heading=0.0, elevation=0.0, candidates=[], viewpoint=("s", "v"))
        assert ep.end() == 1


def test_unauthenticated(start_server):
    s = start_server("--api-key", "the-right-api-key-0123")
    for key in (None, "a-wrong-api-key-012345"):
        with grvln.Navigator(s.target, api_key=key) as nav:
            with pytest.raises(grvln.Unauthenticated):
                nav.model_info()
            with pytest.raises(grvln.Unauthenticated):
                nav.start_episode(INSTRUCTION)
    with grvln.Navigator(s.target, api_key="the-right-api-key-0123") as nav:
        dim = nav.model_info().feature_size
        with nav.start_episode(INSTRUCTION) as ep:
            assert ep.step(panorama(dim), heading=0.0, elevation=0.0, candidates=CANDS).step == 1


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unavailable_after_the_retries():
    import time

    port = _free_port()
    with grvln.Navigator(f"127.0.0.1:{port}", retries=0) as nav:
        with pytest.raises(grvln.Unavailable):
            nav.model_info()
    with grvln.Navigator(f"127.0.0.1:{port}", retries=3, retry_backoff=0.05) as nav:
        t = time.monotonic()
        with pytest.raises(grvln.Unavailable):
            nav.start_episode(INSTRUCTION)
        # three waits of 50-100% of 50, 100 and 200 ms
        assert time.monotonic() - t >= 0.175


def test_deadline_exceeded(start_server):
    # A step waits up to 300 ms for the other open episode's step to join its batch: longer
    # than the deadline.
    s = start_server("--max-queue-delay-us", "300000")
    with grvln.Navigator(s.target, timeout=0.05, retries=0) as nav:
        dim = nav.model_info().feature_size
        idle = nav.start_episode(INSTRUCTION)
        ep = nav.start_episode(INSTRUCTION)
        with pytest.raises(grvln.DeadlineExceeded):
            ep.step(panorama(dim), heading=0.0, elevation=0.0, candidates=[])
        assert ep.steps == 0
        nav.timeout = 5.0
        # the step is sent again with the same number and answered once
        assert ep.step(panorama(dim), heading=0.0, elevation=0.0, candidates=[]).step == 1
        assert ep.end() == 1
        idle.end()


def test_model_info_fields(server):
    with grvln.Navigator(server.target) as nav:
        info = nav.model_info()
    assert info.feature_size > 0 and info.views == 36
    assert info.precision in ("f32", "bf16", "auto")
    assert info.serves_viewpoint_features and info.resume_tokens
    assert info.limits.max_steps > 0
    assert info.config["hidden_size"] == info.hidden_size
