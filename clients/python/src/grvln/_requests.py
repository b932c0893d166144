"""Checking a step's input and building its request, before any call: bad input raises
:class:`~grvln.errors.InvalidArgument` naming the field, and the episode is not touched.
"""

from __future__ import annotations

import math
import os
import time
import uuid
from collections.abc import Mapping, Sequence
from itertools import count
from typing import Any, Optional, Union

import numpy as np

from ._proto import navigator_pb2 as pb
from .errors import InvalidArgument
from .types import Candidate

#: Views per panorama.
VIEWS = 36

#: What `candidates` may hold: Candidate objects or dicts with their keys.
CandidateLike = Union[Candidate, Mapping[str, Any]]

_CANDIDATE_KEYS = ("view_index", "heading", "elevation")
_ids = count()


def new_episode_id(prefix: str = "grvln") -> str:
    """A fresh client-chosen episode id: `prefix`, the process, the time and a counter
    (printable ASCII, at most 128 bytes), so that ids of concurrent clients differ.
    """
    base = "".join(c if 33 <= ord(c) <= 126 else "_" for c in prefix)[:64]
    return f"{base}-{os.getpid():x}-{time.time_ns():x}-{next(_ids)}-{uuid.uuid4().hex[:8]}"


def _finite(name: str, value: Any) -> float:
    if type(value) is float and math.isfinite(value):  # the common case, checked first
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InvalidArgument(f"{name}: expected a number (radians), got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v):
        raise InvalidArgument(f"{name}: expected a finite number, got {v}")
    return v


def _add_candidate(out: Any, i: int, c: CandidateLike) -> None:
    name = f"candidates[{i}]"
    if isinstance(c, Candidate):
        view, heading, elevation, vp = c.view_index, c.heading, c.elevation, c.viewpoint_id
    elif isinstance(c, Mapping):
        missing = [k for k in _CANDIDATE_KEYS if k not in c]
        if missing:
            raise InvalidArgument(f"{name}: missing {', '.join(missing)} (expected view_index, heading, elevation)")
        view, heading, elevation = c["view_index"], c["heading"], c["elevation"]
        vp = c.get("viewpoint_id", "") or ""
    else:
        raise InvalidArgument(f"{name}: expected a grvln.Candidate or a dict, got {type(c).__name__}")
    if isinstance(view, bool) or not isinstance(view, (int, np.integer)) or not 0 <= view < VIEWS:
        raise InvalidArgument(f"{name}.view_index: expected a whole number in 0..{VIEWS - 1}, got {view!r}")
    if not isinstance(vp, str):
        raise InvalidArgument(f"{name}.viewpoint_id: expected a string, got {type(vp).__name__}")
    out.add(
        view_index=int(view),
        heading=_finite(f"{name}.heading", heading),
        elevation=_finite(f"{name}.elevation", elevation),
        viewpoint_id=vp,
    )


def add_candidates(out: Any, candidates: Any) -> None:
    """Appends the candidates to a repeated ``Candidate`` field; refuses a missing list and
    malformed entries (naming the entry and its field).
    """
    if candidates is None or isinstance(candidates, (str, bytes, Mapping)) or not isinstance(candidates, Sequence):
        raise InvalidArgument(
            "candidates: expected a list of grvln.Candidate (or dicts with view_index, heading, "
            "elevation, viewpoint_id); [] when STOP is the only choice"
        )
    for i, c in enumerate(candidates):
        _add_candidate(out, i, c)


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        low = n & 0x7F
        n >>= 7
        if n:
            out.append(low | 0x80)
        else:
            out.append(low)
            return bytes(out)


def features_field(features: Any, feature_size: int) -> bytes:
    """`Observation.features` (field 1, packed little-endian float32) as wire bytes, after
    checking the shape ((36, D) or (36 * D,)), the dtype and that every value is finite.
    """
    arr = np.asarray(features)
    if arr.dtype.kind not in "fiu" or arr.dtype == np.bool_:
        raise InvalidArgument(f"features: expected a float array, got dtype {arr.dtype}")
    expected = VIEWS * feature_size
    if arr.shape not in ((VIEWS, feature_size), (expected,)):
        raise InvalidArgument(
            f"features: expected shape ({VIEWS}, {feature_size}) or ({expected},) "
            f"({VIEWS} views x {feature_size} floats), got {arr.shape}"
        )
    flat = np.ascontiguousarray(arr, dtype="<f4").reshape(-1)
    bad = np.flatnonzero(~np.isfinite(flat))
    if bad.size:
        i = int(bad[0])
        raise InvalidArgument(
            f"features: {bad.size} values are NaN or infinite (the first at view {i // feature_size}, "
            f"index {i % feature_size}: {flat[i]})"
        )
    data = flat.tobytes()
    return b"\x0a" + _varint(len(data)) + data


def checked_viewpoint(viewpoint: Any) -> tuple[str, str]:
    """`viewpoint=(scan, viewpoint_id)`, checked: two non-empty strings."""
    if (
        not isinstance(viewpoint, (tuple, list))
        or len(viewpoint) != 2
        or not all(isinstance(v, str) and v for v in viewpoint)
    ):
        raise InvalidArgument(f"viewpoint: expected (scan, viewpoint_id), two non-empty strings, got {viewpoint!r}")
    return viewpoint[0], viewpoint[1]


def step_request(
    episode_id: str,
    number: int,
    features: Any,
    *,
    heading: Any,
    elevation: Any,
    candidates: Any,
    viewpoint: Any,
    return_attention: bool,
    feature_size: Optional[int],
) -> pb.StepRequest:
    """The StepRequest of step `number`; `feature_size` (D) is needed when features are sent."""
    if features is None and viewpoint is None:
        raise InvalidArgument("features: required (36 x D floats) unless viewpoint=(scan, viewpoint_id) is given")
    if features is not None and viewpoint is not None:
        raise InvalidArgument("features and viewpoint: give one of the two, not both")
    request = pb.StepRequest(episode_id=episode_id, return_attention=bool(return_attention), step=number)
    obs = request.observation  # filled in place: a message passed to a constructor is copied
    if features is not None:
        assert feature_size is not None  # the caller fetched it
        obs.MergeFromString(features_field(features, feature_size))
    else:
        obs.viewpoint.scan, obs.viewpoint.viewpoint_id = checked_viewpoint(viewpoint)
    obs.heading = _finite("heading", heading)
    obs.elevation = _finite("elevation", elevation)
    add_candidates(obs.candidates, candidates)
    return request


def start_request(
    instruction: Optional[str], episode_id: Optional[str], token_ids: Optional[Sequence[int]]
) -> pb.StartEpisodeRequest:
    """The StartEpisodeRequest: an instruction or token ids, and the (generated) episode id."""
    if (instruction is None) == (token_ids is None):
        raise InvalidArgument("instruction: give the instruction text, or token_ids instead (not both)")
    if instruction is not None and (not isinstance(instruction, str) or not instruction.strip()):
        raise InvalidArgument(f"instruction: expected non-empty text, got {instruction!r}")
    if episode_id is None:
        episode_id = new_episode_id()
    if not isinstance(episode_id, str) or not episode_id or not all(33 <= ord(c) <= 126 for c in episode_id):
        raise InvalidArgument(f"episode_id: expected printable ASCII without spaces, got {episode_id!r}")
    request = pb.StartEpisodeRequest(episode_id=episode_id)
    if instruction is not None:
        request.instruction = instruction
    else:
        assert token_ids is not None
        ids = list(token_ids)
        if not all(isinstance(t, (int, np.integer)) and not isinstance(t, bool) and t >= 0 for t in ids):
            raise InvalidArgument("token_ids: expected vocabulary ids (whole numbers >= 0)")
        request.token_ids.extend(int(t) for t in ids)
    return request
