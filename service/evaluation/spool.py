"""A pass over a log replayed from disk: each chunk's arrays spilled to a file of a directory.

Both engines read a log twice, and what the second pass needs is arrays the first one made (the
/v1 chunks as read, service/evaluation/reader.py; Personalizer's scored events,
service/personalizer/offline.py). Memory stays one chunk; the disk holds the log's arrays until the
caller removes the directory.

A chunk's file is its arrays' bytes, each after a header of a few bytes: its dtype (``dtype.str``),
its number of dimensions and its shape. Until 2026-12-25 each array was a .npy of its own
(``np.save``/``np.load``, whose header is a Python literal that ``np.load`` parses with
``ast.literal_eval``): a chunk of Personalizer's 1,000 events (8 arrays, 330 KB) took 2.0 ms to
spill and replay so, 0.6 ms in this format (the same run, 2026-12-25).
"""

from __future__ import annotations

import struct
from collections.abc import Iterator, Sequence
from io import BufferedReader, BufferedWriter
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

_COUNT = struct.Struct("<I")
_DTYPE_BYTES = 8  # the longest dtype text a header holds (e.g. "<U1000000" is refused)
_HEADER = struct.Struct(f"<{_DTYPE_BYTES}sB")
"""An array's dtype (``dtype.str``: ``<f8``, ``|b1``...) and its number of dimensions; its shape follows."""


class ArraySpool:
    """Chunks of arrays written in order, read back in that order (no pickling: plain bytes)."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self.chunks = 0

    def _path(self, index: int) -> Path:
        return self.directory / f"chunk-{index:06d}.bin"

    def write(self, arrays: Sequence[NDArray[Any]]) -> None:
        with self._path(self.chunks).open("wb") as f:
            f.write(_COUNT.pack(len(arrays)))
            for array in arrays:
                _write(f, np.asarray(array))
        self.chunks += 1

    def replay(self) -> Iterator[list[NDArray[Any]]]:
        for index in range(self.chunks):
            with self._path(index).open("rb") as f:
                (count,) = _COUNT.unpack(f.read(_COUNT.size))
                yield [_read(f) for _ in range(count)]


def _write(f: BufferedWriter, array: NDArray[Any]) -> None:
    dtype = array.dtype
    if dtype.hasobject or dtype.names is not None or len(dtype.str) > _DTYPE_BYTES:
        raise ValueError(f"cannot spool an array of dtype {dtype}")  # as np.save without pickling
    f.write(_HEADER.pack(dtype.str.encode(), array.ndim))
    f.write(struct.pack(f"<{array.ndim}q", *array.shape))
    f.write(np.ascontiguousarray(array).data)


def _read(f: BufferedReader) -> NDArray[Any]:
    dtype_text, ndim = _HEADER.unpack(f.read(_HEADER.size))
    shape = struct.unpack(f"<{ndim}q", f.read(8 * ndim))
    array = np.empty(shape, dtype=np.dtype(dtype_text.rstrip(b"\0").decode()))
    if f.readinto(array.data) != array.nbytes:
        raise EOFError("a spooled chunk ends early")
    return array
