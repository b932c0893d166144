"""grvln: the Python client of the GRVLN-BERT navigation service (vln-server).

    import grvln
    with grvln.Navigator("127.0.0.1:50051") as nav:
        with nav.start_episode("walk past the sofa and stop at the door") as ep:
            result = ep.step(features, heading=0.0, elevation=0.0, candidates=candidates)

:mod:`grvln.aio` has the same API on asyncio; :mod:`grvln.r2r` reads R2R episodes, graphs
and feature TSVs, simulates the agent's moves and scores trajectories;
``python -m grvln replay`` replays and scores an episode set against a server.
"""

from ._version import __version__
from .client import Episode, Navigator
from .errors import (
    AlreadyExists,
    DeadlineExceeded,
    FailedPrecondition,
    Internal,
    InvalidArgument,
    NavigatorError,
    NotFound,
    ResourceExhausted,
    Unauthenticated,
    Unavailable,
)
from .types import Candidate, ModelInfo, ServerLimits, StepResult

__all__ = [
    "AlreadyExists",
    "Candidate",
    "DeadlineExceeded",
    "Episode",
    "FailedPrecondition",
    "Internal",
    "InvalidArgument",
    "ModelInfo",
    "Navigator",
    "NavigatorError",
    "NotFound",
    "ResourceExhausted",
    "ServerLimits",
    "StepResult",
    "Unauthenticated",
    "Unavailable",
    "__version__",
]
