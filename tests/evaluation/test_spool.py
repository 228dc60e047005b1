"""The spool's chunks come back as they were written: every dtype and shape the engines spill,
byte for byte, in order; an array it cannot write raw is refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.evaluation.spool import ArraySpool


def test_chunks_come_back_byte_for_byte_in_order(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    chunks = [
        [
            rng.normal(size=(7, 17)),
            rng.normal(size=(4, 35))[:, ::5],  # not contiguous
            np.arange(9, dtype=np.int64) * (k + 1),
            rng.integers(0, 2**63, size=3, dtype=np.uint64),
            rng.random(11) < 0.5,
            np.array(float("nan")),  # 0-d
            np.zeros((0, 3)),
            np.arange(4, dtype=">i4"),  # big-endian
            rng.normal(size=(2, 3, 4)).astype(np.float32),
        ]
        for k in range(3)
    ]
    spool = ArraySpool(tmp_path)
    for arrays in chunks:
        spool.write(arrays)
    replayed = list(spool.replay())
    assert len(replayed) == len(chunks)
    for written, read in zip(chunks, replayed, strict=True):
        assert len(read) == len(written)
        for a, b in zip(written, read, strict=True):
            assert (b.dtype, b.shape) == (a.dtype, a.shape)
            assert np.ascontiguousarray(a).tobytes() == b.tobytes()
            assert b.flags.writeable
    assert list(spool.replay())[1][2].tolist() == chunks[1][2].tolist()  # a second replay too


def test_an_object_array_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="cannot spool"):
        ArraySpool(tmp_path).write([np.array([{"a": 1}], dtype=object)])


def test_a_dtype_whose_text_the_header_cannot_hold_is_refused_not_cut(tmp_path: Path) -> None:
    spool = ArraySpool(tmp_path)
    spool.write([np.zeros(1, dtype="<U100000")])  # 8 characters: the header holds it
    assert next(spool.replay())[0].dtype == np.dtype("<U100000")
    with pytest.raises(ValueError, match="cannot spool"):  # 9: it was cut to <U100000 and misread
        spool.write([np.zeros(1, dtype="<U1000000")])
