"""Exceptions: one class per gRPC status the server answers with.

Every failed call raises a :class:`NavigatorError` subclass carrying the status code and the
server's message (which names the field and what was expected). Bad input the client can
see raises :class:`InvalidArgument` before any call is made.
"""

from __future__ import annotations

from typing import Optional

import grpc


class NavigatorError(Exception):
    """A call to the navigation service failed.

    Attributes:
        code: the gRPC status code (``grpc.StatusCode``).
        message: the server's message (or the client's, for input it refused itself).
    """

    #: The status code this class stands for (the base class: any).
    CODE: Optional[grpc.StatusCode] = None

    def __init__(self, message: str, code: Optional[grpc.StatusCode] = None) -> None:
        self.code: grpc.StatusCode = code or self.CODE or grpc.StatusCode.UNKNOWN
        self.message = message
        super().__init__(f"{self.code.name}: {message}")


class InvalidArgument(NavigatorError):
    """A field of the request is malformed (the message names it and what was expected)."""

    CODE = grpc.StatusCode.INVALID_ARGUMENT


class NotFound(NavigatorError):
    """The episode (or a viewpoint by reference) does not exist, or has ended."""

    CODE = grpc.StatusCode.NOT_FOUND


class AlreadyExists(NavigatorError):
    """A client-chosen episode id is already in use."""

    CODE = grpc.StatusCode.ALREADY_EXISTS


class FailedPrecondition(NavigatorError):
    """The request does not fit the episode's state (step number, step limit, model)."""

    CODE = grpc.StatusCode.FAILED_PRECONDITION


class ResourceExhausted(NavigatorError):
    """The server is full: sessions, session memory, queue or message size."""

    CODE = grpc.StatusCode.RESOURCE_EXHAUSTED


class Unauthenticated(NavigatorError):
    """The API key is missing or is not the one the server accepts."""

    CODE = grpc.StatusCode.UNAUTHENTICATED


class Unavailable(NavigatorError):
    """The server could not be reached (after the configured retries)."""

    CODE = grpc.StatusCode.UNAVAILABLE


class DeadlineExceeded(NavigatorError):
    """The call did not finish within the timeout."""

    CODE = grpc.StatusCode.DEADLINE_EXCEEDED


class Internal(NavigatorError):
    """The server failed on valid input (a server bug)."""

    CODE = grpc.StatusCode.INTERNAL


_BY_CODE = {
    cls.CODE: cls
    for cls in (
        InvalidArgument,
        NotFound,
        AlreadyExists,
        FailedPrecondition,
        ResourceExhausted,
        Unauthenticated,
        Unavailable,
        DeadlineExceeded,
        Internal,
    )
}


def error_for(code: grpc.StatusCode, message: str, call: str = "") -> NavigatorError:
    """The exception for a status: the subclass of `code`, else :class:`NavigatorError`."""
    cls = _BY_CODE.get(code, NavigatorError)
    text = f"{call}: {message}" if call else message
    return cls(text, code)


def from_rpc_error(error: grpc.RpcError, call: str = "") -> NavigatorError:
    """The exception for a failed gRPC call (`call` names it in the message)."""
    code = error.code() if hasattr(error, "code") else grpc.StatusCode.UNKNOWN
    details = (error.details() if hasattr(error, "details") else str(error)) or ""
    # A server that enforces the call's grpc-timeout itself (tonic) answers CANCELLED "Timeout
    # expired" when it gets there before the client's own deadline fires: the same deadline.
    if code == grpc.StatusCode.CANCELLED and "Timeout expired" in details:
        code = grpc.StatusCode.DEADLINE_EXCEEDED
    return error_for(code or grpc.StatusCode.UNKNOWN, details, call)
