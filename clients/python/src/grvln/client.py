"""The synchronous client: :class:`Navigator` and its :class:`Episode`."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any, Optional

import grpc

from . import _requests
from ._connection import Connection, Pem
from ._episode import EpisodeState
from ._proto import navigator_pb2 as pb
from ._proto import navigator_pb2_grpc as pb_grpc
from ._retry import Attempts, Next, RetryPolicy
from .errors import from_rpc_error
from .types import ModelInfo, StepResult


class Navigator:
    """A connection to a vln-server.

    Args:
        target: ``HOST:PORT``, ``http://HOST:PORT`` or ``https://HOST:PORT``.
        tls_ca: the CA certificate (PEM path or bytes) that signed the server's certificate;
            an ``https://`` target or `tls_ca` means TLS (``https://`` alone trusts the
            system's roots).
        tls_cert, tls_key: this client's certificate and key for mutual TLS.
        api_key: sent as ``authorization: Bearer <key>`` to servers started with --api-key.
        retries: retries of a call that could not reach the server (exponential backoff from
            `retry_backoff` seconds, at most 2 s apart); steps carry their number, so a
            retried step is never taken twice. 0: fail at once.
        timeout: the deadline of each call, seconds.
        tls_domain: the name to check in the server's certificate [default: the target's host].
        retry_backoff: the first retry's wait, seconds.
        interceptors: grpc client interceptors wrapped around the channel.
    """

    def __init__(
        self,
        target: str = "127.0.0.1:50051",
        *,
        tls_ca: Optional[Pem] = None,
        tls_cert: Optional[Pem] = None,
        tls_key: Optional[Pem] = None,
        api_key: Optional[str] = None,
        retries: int = 8,
        timeout: float = 30.0,
        tls_domain: Optional[str] = None,
        retry_backoff: float = 0.1,
        interceptors: Sequence[Any] = (),
    ) -> None:
        self._conn = Connection.parse(
            target, tls_ca=tls_ca, tls_cert=tls_cert, tls_key=tls_key, tls_domain=tls_domain, api_key=api_key
        )
        self.target = target
        self.timeout = timeout
        self.retry = RetryPolicy(retries=retries, initial_backoff=retry_backoff, max_backoff=max(2.0, retry_backoff))
        if self._conn.credentials is not None:
            channel = grpc.secure_channel(self._conn.address, self._conn.credentials, options=self._conn.options)
        else:
            channel = grpc.insecure_channel(self._conn.address, options=self._conn.options)
        self._channel = channel
        if interceptors:
            channel = grpc.intercept_channel(channel, *interceptors)
        self._stub = pb_grpc.NavigatorStub(channel)
        self._info: Optional[ModelInfo] = None

    def _call(self, method: Any, request: Any, what: str, episode_id: str = "") -> Any:
        """One call, retried while the server cannot be reached."""
        attempts = Attempts(self.retry)
        while True:
            try:
                return method(request, timeout=self.timeout, metadata=self._conn.metadata(episode_id))
            except grpc.RpcError as e:
                if attempts.after_error(e) is Next.RETRY:
                    time.sleep(attempts.next_wait())
                    continue
                raise from_rpc_error(e, what) from None

    def model_info(self) -> ModelInfo:
        """The loaded model and the server's limits (fetched anew each call)."""
        info = ModelInfo.from_proto(self._call(self._stub.GetModelInfo, pb.GetModelInfoRequest(), "GetModelInfo"))
        self._info = info
        return info

    def _feature_size(self) -> int:
        if self._info is None:
            self.model_info()
        assert self._info is not None
        return self._info.feature_size

    def start_episode(
        self,
        instruction: Optional[str] = None,
        *,
        episode_id: Optional[str] = None,
        token_ids: Optional[Sequence[int]] = None,
    ) -> Episode:
        """Starts an episode with an instruction (or pre-tokenized `token_ids`: [CLS] first,
        [SEP] last); `episode_id` is generated when absent.
        """
        request = _requests.start_request(instruction, episode_id, token_ids)
        attempts = Attempts(self.retry)
        while True:
            try:
                reply = self._stub.StartEpisode(
                    request, timeout=self.timeout, metadata=self._conn.metadata(request.episode_id)
                )
                return Episode(self, request.episode_id, reply, attempts.attempt)
            except grpc.RpcError as e:
                # An earlier try reached the server and only its reply was lost.
                if e.code() == grpc.StatusCode.ALREADY_EXISTS and attempts.failed:
                    return Episode(self, request.episode_id, None, attempts.attempt)
                if attempts.after_error(e) is Next.RETRY:
                    time.sleep(attempts.next_wait())
                    continue
                raise from_rpc_error(e, "StartEpisode") from None

    def resume_episode(self, resume_token: bytes, *, episode_id: str = "") -> Episode:
        """Continues an episode from a resume token (a StepResult's or Episode's
        ``resume_token``), on any replica with the same model and --resume-secret.
        """
        episode = Episode(self, episode_id, None, 0)
        episode.resume_token = bytes(resume_token)
        episode._resume()
        return episode

    def close(self) -> None:
        """Closes the channel."""
        self._channel.close()

    def __enter__(self) -> Navigator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Episode(EpisodeState):
    """One episode on a :class:`Navigator`: :meth:`step` once per move, then :meth:`end`
    (or use it as a context manager, which ends it on exit). One step at a time.
    """

    def __init__(self, nav: Navigator, episode_id: str, started: Optional[pb.StartEpisodeResponse], retries: int):
        super().__init__(episode_id, started)
        self._nav = nav
        self.retries = retries

    def _md(self) -> tuple[tuple[str, str], ...]:
        """The calls' metadata, made once per episode id."""
        if self._metadata is None:
            self._metadata = self._nav._conn.metadata(self.id)
        return self._metadata

    def step(
        self,
        features: Any = None,
        *,
        heading: float,
        elevation: float,
        candidates: Sequence[Any],
        viewpoint: Optional[tuple[str, str]] = None,
        return_attention: bool = False,
    ) -> StepResult:
        """Takes the next step: `features` (36 x D float32, as (36, D) or (36*D,)) or
        `viewpoint=(scan, viewpoint_id)` of the server's feature store, the agent's heading
        and elevation (radians) and the navigable `candidates` ([] leaves STOP only).

        Bad input raises :class:`~grvln.InvalidArgument` before any call, and a rejected
        step leaves the episode as it was: the next good step is the one the server expects.
        """
        self._check_open()
        feature_size = self._nav._feature_size() if features is not None else None
        number = self.steps + 1
        request = _requests.step_request(
            self.id,
            number,
            features,
            heading=heading,
            elevation=elevation,
            candidates=candidates,
            viewpoint=viewpoint,
            return_attention=return_attention,
            feature_size=feature_size,
        )
        nav = self._nav
        attempts = Attempts(nav.retry)
        while True:
            try:
                reply = nav._stub.Step(request, timeout=nav.timeout, metadata=self._md())
                break
            except grpc.RpcError as e:
                what = attempts.after_step_error(e, self.resume_token)
                if what is Next.RETRY:
                    self.retries += 1
                    time.sleep(attempts.next_wait())
                elif what is Next.RESUME:
                    # The replica that held the episode is gone and no other has it.
                    attempts.resumed = True
                    self.retries += 1
                    self._resume()
                else:
                    raise from_rpc_error(e, f'Step {number} of episode "{self.id}"') from None
        self._answered(reply)
        return StepResult.from_proto(reply, return_attention)

    def _resume(self) -> None:
        request = pb.StartEpisodeRequest(episode_id=self.id, resume_token=self.resume_token)
        reply = self._nav._call(self._nav._stub.StartEpisode, request, f'StartEpisode (resume) of "{self.id}"', self.id)
        self._started(reply)

    def end(self) -> int:
        """Ends the episode and frees its session; returns the steps it took. Ending an ended
        episode again does nothing.
        """
        if self.ended:
            return self._ended_steps
        nav = self._nav
        request = pb.EndEpisodeRequest(episode_id=self.id)
        attempts = Attempts(nav.retry)
        while True:
            try:
                steps = nav._stub.EndEpisode(request, timeout=nav.timeout, metadata=self._md()).steps
                break
            except grpc.RpcError as e:
                # A try before reached the server and only its reply was lost.
                if e.code() == grpc.StatusCode.NOT_FOUND and attempts.failed:
                    steps = self.steps
                    break
                if attempts.after_error(e) is Next.RETRY:
                    self.retries += 1
                    time.sleep(attempts.next_wait())
                    continue
                raise from_rpc_error(e, f'EndEpisode of "{self.id}"') from None
        self.ended, self._ended_steps = True, steps
        return steps

    def __enter__(self) -> Episode:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.end()
            return
        # Do not hide the error that is leaving the block.
        try:
            self.end()
        except Exception:
            pass
