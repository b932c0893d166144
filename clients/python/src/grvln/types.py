"""The values the API takes and returns: candidates, step results, the model description."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Optional

import numpy as np

from ._proto import navigator_pb2 as pb


@dataclass(frozen=True)
class Candidate:
    """A navigable neighbour: the view (0..35) it lies in, its heading relative to the agent
    and its elevation (radians), and optionally its viewpoint id (echoed back as
    :attr:`StepResult.action_viewpoint_id`).
    """

    view_index: int
    heading: float
    elevation: float
    viewpoint_id: str = ""


@dataclass(frozen=True)
class StepResult:
    """The model's answer for one step.

    Attributes:
        probabilities: one per candidate in request order, then STOP last (float32).
        action: index of the most probable entry; ``len(candidates)`` means STOP.
        stop: True when the action is STOP.
        action_viewpoint_id: the chosen candidate's ``viewpoint_id`` ("" for STOP).
        step: the step number answered, from 1.
        view_probabilities: probability mass per view (36, float32); STOP is in no view.
        language_attention: attention over the instruction tokens, only with
            ``return_attention=True`` (else None).
        resume_token: token to continue the episode on another replica (b"" when the server
            has no resume secret).
        episode_id: the episode.
    """

    probabilities: np.ndarray
    action: int
    stop: bool
    action_viewpoint_id: str
    step: int
    view_probabilities: np.ndarray
    language_attention: Optional[np.ndarray]
    resume_token: bytes
    episode_id: str

    @classmethod
    def from_proto(cls, reply: pb.StepResponse, attention: bool) -> StepResult:
        """Builds the result from a StepResponse."""
        return cls(
            probabilities=np.fromiter(reply.probabilities, dtype=np.float32, count=len(reply.probabilities)),
            action=int(reply.action),
            stop=bool(reply.stop),
            action_viewpoint_id=reply.action_viewpoint_id,
            step=int(reply.step),
            view_probabilities=np.asarray(reply.view_probabilities, dtype=np.float32),
            language_attention=(np.asarray(reply.language_attention, dtype=np.float32) if attention else None),
            resume_token=bytes(reply.resume_token),
            episode_id=reply.episode_id,
        )


@dataclass(frozen=True)
class ServerLimits:
    """Limits the server enforces (``ModelInfo.limits``)."""

    max_sessions: int
    max_steps: int
    idle_ttl_seconds: float
    max_lifetime_seconds: float
    max_batch_size: int
    max_queue_delay_micros: int
    max_message_bytes: int
    max_session_memory_bytes: int


@dataclass(frozen=True)
class ModelInfo:
    """The loaded model and the server's limits: every field of ``vln.v1.ModelInfo``."""

    name: str
    version: str
    trained: bool
    checksum: str
    feature_size: int
    views: int
    hidden_size: int
    num_layers: int
    num_heads: int
    max_tokens: int
    vocab_size: int
    state_update: str
    config_json: str
    limits: ServerLimits
    active_sessions: int
    session_memory_bytes: int
    session_store: str
    resume_tokens: bool
    precision: str
    compute_path: str
    architecture: str
    serves_viewpoint_features: bool

    @classmethod
    def from_proto(cls, info: pb.ModelInfo) -> ModelInfo:
        """Builds the description from a ModelInfo message."""
        values: dict[str, Any] = {f.name: getattr(info, f.name) for f in fields(cls) if f.name != "limits"}
        limits = ServerLimits(**{f.name: getattr(info.limits, f.name) for f in fields(ServerLimits)})
        return cls(limits=limits, **values)

    @property
    def config(self) -> dict[str, Any]:
        """The model configuration (``config_json`` parsed)."""
        import json

        return json.loads(self.config_json) if self.config_json else {}
