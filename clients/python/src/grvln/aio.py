"""The asyncio client: the same API as :mod:`grvln.client` on ``grpc.aio``.

Each method is the awaitable twin of the sync one; what both decide (input checks, retry,
resume, error mapping) lives once, in ``grvln._requests``, ``grvln._retry`` and
``grvln.errors``, so only the waiting differs.

For many episodes from one process::

    async with grvln.aio.Navigator("127.0.0.1:50051") as nav:
        ep = await nav.start_episode("walk past the sofa and stop at the door")
        result = await ep.step(features, heading=0.0, elevation=0.0, candidates=cands)
        await ep.end()
"""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from typing import Any, Optional

import grpc
import grpc.aio

from . import _requests
from ._connection import Connection, Pem
from ._episode import EpisodeState
from ._proto import navigator_pb2 as pb
from ._proto import navigator_pb2_grpc as pb_grpc
from ._retry import Attempts, Next, RetryPolicy
from .errors import from_rpc_error
from .types import ModelInfo, StepResult

__all__ = ["Navigator", "Episode"]


class Navigator:
    """A connection to a vln-server on ``grpc.aio``; the arguments of
    :class:`grvln.Navigator`. Create it inside a running event loop.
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
        icepts = list(interceptors) or None
        if self._conn.credentials is not None:
            self._channel = grpc.aio.secure_channel(
                self._conn.address, self._conn.credentials, options=self._conn.options, interceptors=icepts
            )
        else:
            self._channel = grpc.aio.insecure_channel(
                self._conn.address, options=self._conn.options, interceptors=icepts
            )
        self._stub = pb_grpc.NavigatorStub(self._channel)
        self._info: Optional[ModelInfo] = None

    async def _call(self, method: Any, request: Any, what: str, episode_id: str = "") -> Any:
        attempts = Attempts(self.retry)
        while True:
            try:
                return await method(request, timeout=self.timeout, metadata=self._conn.metadata(episode_id))
            except grpc.RpcError as e:
                if attempts.after_error(e) is Next.RETRY:
                    await asyncio.sleep(attempts.next_wait())
                    continue
                raise from_rpc_error(e, what) from None

    async def model_info(self) -> ModelInfo:
        """The loaded model and the server's limits (fetched anew each call)."""
        info = ModelInfo.from_proto(await self._call(self._stub.GetModelInfo, pb.GetModelInfoRequest(), "GetModelInfo"))
        self._info = info
        return info

    async def _feature_size(self) -> int:
        if self._info is None:
            await self.model_info()
        assert self._info is not None
        return self._info.feature_size

    async def start_episode(
        self,
        instruction: Optional[str] = None,
        *,
        episode_id: Optional[str] = None,
        token_ids: Optional[Sequence[int]] = None,
    ) -> Episode:
        """Starts an episode (see :meth:`grvln.Navigator.start_episode`)."""
        request = _requests.start_request(instruction, episode_id, token_ids)
        attempts = Attempts(self.retry)
        while True:
            try:
                reply = await self._stub.StartEpisode(
                    request, timeout=self.timeout, metadata=self._conn.metadata(request.episode_id)
                )
                return Episode(self, request.episode_id, reply, attempts.attempt)
            except grpc.RpcError as e:
                if e.code() == grpc.StatusCode.ALREADY_EXISTS and attempts.failed:
                    return Episode(self, request.episode_id, None, attempts.attempt)
                if attempts.after_error(e) is Next.RETRY:
                    await asyncio.sleep(attempts.next_wait())
                    continue
                raise from_rpc_error(e, "StartEpisode") from None

    async def resume_episode(self, resume_token: bytes, *, episode_id: str = "") -> Episode:
        """Continues an episode from a resume token (see :meth:`grvln.Navigator.resume_episode`)."""
        episode = Episode(self, episode_id, None, 0)
        episode.resume_token = bytes(resume_token)
        await episode._resume()
        return episode

    async def close(self) -> None:
        """Closes the channel."""
        await self._channel.close(None)

    async def __aenter__(self) -> Navigator:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


class Episode(EpisodeState):
    """One episode on an asyncio :class:`Navigator` (see :class:`grvln.Episode`); ``async
    with`` ends it on exit.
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

    async def step(
        self,
        features: Any = None,
        *,
        heading: float,
        elevation: float,
        candidates: Sequence[Any],
        viewpoint: Optional[tuple[str, str]] = None,
        return_attention: bool = False,
    ) -> StepResult:
        """Takes the next step (see :meth:`grvln.Episode.step`)."""
        self._check_open()
        feature_size = await self._nav._feature_size() if features is not None else None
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
                reply = await nav._stub.Step(request, timeout=nav.timeout, metadata=self._md())
                break
            except grpc.RpcError as e:
                what = attempts.after_step_error(e, self.resume_token)
                if what is Next.RETRY:
                    self.retries += 1
                    await asyncio.sleep(attempts.next_wait())
                elif what is Next.RESUME:
                    attempts.resumed = True
                    self.retries += 1
                    await self._resume()
                else:
                    raise from_rpc_error(e, f'Step {number} of episode "{self.id}"') from None
        self._answered(reply)
        return StepResult.from_proto(reply, return_attention)

    async def _resume(self) -> None:
        request = pb.StartEpisodeRequest(episode_id=self.id, resume_token=self.resume_token)
        reply = await self._nav._call(
            self._nav._stub.StartEpisode, request, f'StartEpisode (resume) of "{self.id}"', self.id
        )
        self._started(reply)

    async def end(self) -> int:
        """Ends the episode and frees its session; returns the steps it took."""
        if self.ended:
            return self._ended_steps
        nav = self._nav
        request = pb.EndEpisodeRequest(episode_id=self.id)
        attempts = Attempts(nav.retry)
        while True:
            try:
                reply = await nav._stub.EndEpisode(request, timeout=nav.timeout, metadata=self._md())
                steps = reply.steps
                break
            except grpc.RpcError as e:
                if e.code() == grpc.StatusCode.NOT_FOUND and attempts.failed:
                    steps = self.steps
                    break
                if attempts.after_error(e) is Next.RETRY:
                    self.retries += 1
                    await asyncio.sleep(attempts.next_wait())
                    continue
                raise from_rpc_error(e, f'EndEpisode of "{self.id}"') from None
        self.ended, self._ended_steps = True, steps
        return steps

    async def __aenter__(self) -> Episode:
        return self

    async def __aexit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            await self.end()
            return
        try:
            await self.end()
        except Exception:
            pass
