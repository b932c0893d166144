"""Which failures are retried and how long to wait: the rules of vln-client (server/README.md,
"Safe retries"), shared by the sync and the asyncio clients.
"""

from __future__ import annotations

import enum
import random
from dataclasses import dataclass

import grpc

# Details of a status that grpc made on this side from a broken connection, or a balancer's
# gateway error (HTTP 502/503/504) that reached the client as an undecodable body.
_TRANSPORT_HINTS = (
    "Stream removed",
    "Socket closed",
    "Connection reset",
    "Broken pipe",
    "RST_STREAM",
    "GOAWAY",
    "status: 502",
    "status: 503",
    "status: 504",
)


@dataclass(frozen=True)
class RetryPolicy:
    """Up to `retries` retries, waiting `initial_backoff` seconds, then twice as long each
    time up to `max_backoff` (each wait 50-100% of that, at random).
    """

    retries: int = 8
    initial_backoff: float = 0.1
    max_backoff: float = 2.0

    def backoff(self, attempt: int) -> float:
        """The wait before retry number `attempt` (from 0), seconds."""
        full = min(self.initial_backoff * (2 ** min(attempt, 20)), max(self.max_backoff, self.initial_backoff))
        return full * random.uniform(0.5, 1.0)


def is_retryable(error: grpc.RpcError) -> bool:
    """True for a call that could not reach the server: UNAVAILABLE, or a status grpc made
    from a broken connection or a balancer's gateway error.
    """
    code = error.code() if hasattr(error, "code") else None
    if code == grpc.StatusCode.UNAVAILABLE:
        return True
    if code in (grpc.StatusCode.UNKNOWN, grpc.StatusCode.INTERNAL, grpc.StatusCode.CANCELLED):
        details = (error.details() if hasattr(error, "details") else "") or ""
        return any(h in details for h in _TRANSPORT_HINTS)
    return False


#: The metadata key of a NOT_FOUND that says what the replica knows of the episode:
#: "unknown", "ended" or "evicted" (server/README.md, "Status codes").
EPISODE_STATE_KEY = "vln-episode-state"


def episode_state(error: grpc.RpcError) -> str:
    """The ``vln-episode-state`` a NOT_FOUND carries ("" when it has none)."""
    for getter in ("trailing_metadata", "initial_metadata"):
        md = getattr(error, getter, None)
        try:
            pairs = md() if callable(md) else None
        except Exception:  # a status made on this side has no metadata
            pairs = None
        for key, value in pairs or ():
            if key == EPISODE_STATE_KEY:
                return value if isinstance(value, str) else value.decode()
    return ""


class Next(enum.Enum):
    """What a failed call leads to."""

    RETRY = "retry"
    RESUME = "resume"
    RAISE = "raise"


@dataclass
class Attempts:
    """The tries of one call: how many retries were spent, whether any failed to reach the
    server, whether the episode was resumed from its token.
    """

    policy: RetryPolicy
    attempt: int = 0
    failed: bool = False
    resumed: bool = False

    def after_step_error(self, error: grpc.RpcError, token: bytes) -> Next:
        """A Step failed: retry it (the server was unreachable), resume the episode from its
        token (it is gone after such a failure, or the replica answering never knew it: its
        replica and store record were lost; never when it says the episode ended) or give up.
        """
        if is_retryable(error) and self.attempt < self.policy.retries:
            return Next.RETRY
        lost = self.failed or episode_state(error) == "unknown"
        if error.code() == grpc.StatusCode.NOT_FOUND and lost and not self.resumed and token:
            return Next.RESUME
        return Next.RAISE

    def after_error(self, error: grpc.RpcError) -> Next:
        """Any other call failed: retry it or give up."""
        if is_retryable(error) and self.attempt < self.policy.retries:
            return Next.RETRY
        return Next.RAISE

    def next_wait(self) -> float:
        """Counts a retry; returns the wait before it."""
        wait = self.policy.backoff(self.attempt)
        self.attempt += 1
        self.failed = True
        return wait
