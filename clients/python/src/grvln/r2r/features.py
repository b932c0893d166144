"""The standard precomputed panorama-feature TSV (``scanId, viewpointId, image_w, image_h,
vfov, features``, tab separated, `features` the base64 of 36 x D little-endian float32,
view-major), e.g. ResNet-152-imagenet.tsv with D = 2048.
"""

from __future__ import annotations

import base64
import gzip
import mmap
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Optional

import numpy as np

from .graph import PathLike

VIEWS = 36
FIELDS = ("scanId", "viewpointId", "image_w", "image_h", "vfov", "features")


def _decode(line: bytes, where: str) -> tuple[str, str, np.ndarray]:
    fields = line.rstrip(b"\r\n").split(b"\t")
    if len(fields) != 6:
        raise ValueError(f"{where}: {len(fields)} tab-separated fields, expected 6 ({', '.join(FIELDS)})")
    scan, vp = fields[0].decode(), fields[1].decode()
    try:
        raw = base64.b64decode(fields[5].strip(), validate=True)
    except ValueError as e:
        raise ValueError(f"{where}: viewpoint {vp!r}: features are not valid base64: {e}") from None
    if len(raw) == 0 or len(raw) % (4 * VIEWS):
        raise ValueError(f"{where}: viewpoint {vp!r}: {len(raw)} feature bytes, expected a multiple of {4 * VIEWS}")
    return scan, vp, np.frombuffer(raw, dtype="<f4").reshape(VIEWS, -1)


def _is_header(line: bytes) -> bool:
    return line.startswith(b"scanId")


class FeatureTsv:
    """The panoramas of a feature TSV, by (scan, viewpoint).

    A plain file is indexed once (the offset of each line) and read on demand through a
    memory map, so a 3 GB TSV costs only its index; a ``.gz`` file is decoded into memory.
    `scans` keeps only those scans.
    """

    def __init__(self, path: PathLike, scans: Optional[Iterable[str]] = None) -> None:
        self.path = Path(path)
        wanted = None if scans is None else {s.encode() for s in scans}
        self._rows: dict[tuple[str, str], np.ndarray] = {}
        self._offsets: dict[tuple[str, str], tuple[int, int]] = {}
        self._map: Optional[mmap.mmap] = None
        self.dim: Optional[int] = None
        if self.path.suffix == ".gz":
            with gzip.open(self.path, "rb") as f:
                for no, line in enumerate(f, 1):
                    if not line.strip() or (no == 1 and _is_header(line)):
                        continue
                    if wanted is not None and line.split(b"\t", 1)[0] not in wanted:
                        continue
                    scan, vp, feats = _decode(line, f"{self.path} line {no}")
                    self._check_dim(feats, f"{self.path} line {no}")
                    self._rows[(scan, vp)] = feats
        else:
            with open(self.path, "rb") as f:
                self._map = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if self.path.stat().st_size else None
            self._index(wanted)

    def _index(self, wanted: Optional[set[bytes]]) -> None:
        m = self._map
        if m is None:
            return
        at, no = 0, 0
        size = len(m)
        while at < size:
            end = m.find(b"\n", at)
            end = size if end < 0 else end + 1
            no += 1
            head = m[at : min(end, at + 256)]
            if head.strip() and not (no == 1 and _is_header(head)):
                parts = head.split(b"\t", 2)
                if len(parts) < 3:
                    raise ValueError(f"{self.path} line {no}: expected 6 tab-separated fields")
                if wanted is None or parts[0] in wanted:
                    self._offsets[(parts[0].decode(), parts[1].decode())] = (at, end)
                    if self.dim is None:
                        _, _, feats = _decode(m[at:end], f"{self.path} line {no}")
                        self.dim = feats.shape[1]
            at = end

    def _check_dim(self, feats: np.ndarray, where: str) -> None:
        if self.dim is None:
            self.dim = feats.shape[1]
        elif feats.shape[1] != self.dim:
            raise ValueError(f"{where}: 36 x {feats.shape[1]} floats, expected 36 x {self.dim}")

    def __len__(self) -> int:
        return len(self._rows) + len(self._offsets)

    def __contains__(self, key: object) -> bool:
        return key in self._rows or key in self._offsets

    def keys(self) -> Iterator[tuple[str, str]]:
        """Every (scan, viewpoint) held."""
        yield from self._rows
        yield from self._offsets

    def get(self, scan: str, viewpoint: str) -> np.ndarray:
        """The (36, D) float32 panorama of a viewpoint (KeyError naming it when absent)."""
        key = (scan, viewpoint)
        row = self._rows.get(key)
        if row is not None:
            return row
        span = self._offsets.get(key)
        if span is None or self._map is None:
            raise KeyError(f"{self.path}: no features for viewpoint {viewpoint!r} of scan {scan!r}")
        _, _, feats = _decode(self._map[span[0] : span[1]], f"{self.path} at byte {span[0]}")
        self._check_dim(feats, f"{self.path} at byte {span[0]}")
        return feats

    def close(self) -> None:
        """Releases the memory map."""
        if self._map is not None:
            self._map.close()
            self._map = None

    def __enter__(self) -> FeatureTsv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def tsv_line(
    scan: str, viewpoint: str, features: np.ndarray, image_w: int = 640, image_h: int = 480, vfov: float = 60
) -> str:
    """One TSV line (newline included) for a (36, D) panorama."""
    data = np.ascontiguousarray(features, dtype="<f4").reshape(-1)
    if data.size == 0 or data.size % VIEWS:
        raise ValueError(f"features: expected 36 x D floats, got {data.size}")
    b64 = base64.b64encode(data.tobytes()).decode()
    return f"{scan}\t{viewpoint}\t{image_w}\t{image_h}\t{vfov:g}\t{b64}\n"
