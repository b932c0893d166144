"""Test helpers: interceptors that count calls or lose a reply, and a benchmark observation."""

from __future__ import annotations

import grpc
import numpy as np


class LostReply(grpc.RpcError):
    """What a client sees when the connection breaks after the server answered."""

    def code(self) -> grpc.StatusCode:
        return grpc.StatusCode.UNAVAILABLE

    def details(self) -> str:
        return "Socket closed (reply lost in the test)"


class Calls(grpc.UnaryUnaryClientInterceptor):
    """Counts the calls of each method; loses the reply of Step number `lose_step` once (the
    server has answered it: the step was taken)."""

    def __init__(self, lose_step: int = 0) -> None:
        self.counts: dict[str, int] = {}
        self.lose_step = lose_step
        self.lost = False

    def intercept_unary_unary(self, continuation, details, request):
        method = details.method.rsplit("/", 1)[-1]
        self.counts[method] = self.counts.get(method, 0) + 1
        outcome = continuation(details, request)
        if method == "Step" and request.step == self.lose_step and not self.lost:
            outcome.result()  # the server answered
            self.lost = True
            raise LostReply()
        return outcome

    def count(self, method: str) -> int:
        return self.counts.get(method, 0)


def panorama(dim: int, seed: int = 0) -> np.ndarray:
    """A (36, dim) float32 panorama."""
    return np.random.default_rng(seed).standard_normal((36, dim)).astype(np.float32)
