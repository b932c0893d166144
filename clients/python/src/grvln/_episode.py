"""What an episode knows on the client side, shared by the sync and the asyncio clients."""

from __future__ import annotations

from typing import Optional

from ._proto import navigator_pb2 as pb
from .errors import NotFound


class EpisodeState:
    """The episode as the server last described it, and the client's count of its steps.

    Attributes:
        id: the episode id (also sent as the ``x-episode-id`` header).
        token_ids: the token ids the model reads; tokens: the same as text.
        truncated: True when the instruction was cut to the model's maximum.
        model_name, model_version: the model that answers.
        max_steps: the most steps the episode may take.
        resumed_steps: steps already taken when it was continued from a resume token.
        steps: steps answered so far (the next step is ``steps + 1``).
        resume_token: the latest resume token (b"" when the server issues none).
        retries: calls retried because the server could not be reached, or resumed.
        ended: True once :meth:`end` succeeded.
    """

    def __init__(self, episode_id: str, started: Optional[pb.StartEpisodeResponse]) -> None:
        self.id = episode_id
        self.token_ids: list[int] = []
        self.tokens: list[str] = []
        self.truncated = False
        self.model_name = ""
        self.model_version = ""
        self.max_steps = 0
        self.resumed_steps = 0
        self.steps = 0
        self.resume_token = b""
        self.retries = 0
        self.ended = False
        self._ended_steps = 0
        self._metadata: Optional[tuple[tuple[str, str], ...]] = None
        if started is not None:
            self._started(started)

    def _started(self, r: pb.StartEpisodeResponse) -> None:
        self.id = r.episode_id or self.id
        self._metadata = None
        self.token_ids = list(r.token_ids)
        self.tokens = list(r.tokens)
        self.truncated = r.truncated
        self.model_name = r.model_name
        self.model_version = r.model_version
        self.max_steps = r.max_steps
        self.resumed_steps = r.resumed_steps
        self.steps = max(self.steps, r.resumed_steps)
        if r.resume_token:
            self.resume_token = bytes(r.resume_token)

    def _answered(self, r: pb.StepResponse) -> None:
        self.steps = r.step
        if r.resume_token:
            self.resume_token = bytes(r.resume_token)

    def _check_open(self) -> None:
        if self.ended:
            raise NotFound(f'episode "{self.id}" has ended ({self._ended_steps} steps); start a new one')

    def __repr__(self) -> str:
        state = "ended" if self.ended else "open"
        return f"<{type(self).__name__} {self.id!r} {state}, {self.steps} steps>"
