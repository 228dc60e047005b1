"""A pass over a log replayed from disk: each chunk's arrays spilled to a .npy file of a directory.

Both engines read a log twice, and what the second pass needs is arrays the first one made (the
/v1 chunks as read, service/evaluation/reader.py; Personalizer's scored events,
service/personalizer/offline.py). Memory stays one chunk; the disk holds the log's arrays until the
caller removes the directory.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray


class ArraySpool:
    """Chunks of arrays written in order, read back in that order (no pickling: plain .npy)."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self.chunks = 0

    def _path(self, index: int) -> Path:
        return self.directory / f"chunk-{index:06d}.npy"

    def write(self, arrays: Sequence[NDArray[Any]]) -> None:
        with self._path(self.chunks).open("wb") as f:
            np.save(f, np.array(len(arrays)), allow_pickle=False)
            for array in arrays:
                np.save(f, array, allow_pickle=False)
        self.chunks += 1

    def replay(self) -> Iterator[list[NDArray[Any]]]:
        for index in range(self.chunks):
            with self._path(index).open("rb") as f:
                count = int(np.load(f, allow_pickle=False))
                yield [np.load(f, allow_pickle=False) for _ in range(count)]
