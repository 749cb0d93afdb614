"""The raw records kept in the store: each record's columns packed losslessly and compressed.

Content-addressed by the record's hash (:func:`stingcal.hashing.record_hash`, the one the run
row already holds).  Each column is stored as float32 when every sample survives the round
trip float64 -> float32 -> float64 exactly (a binary DAQ's single-precision samples, an
ADC's codes times a power-of-two step), else as float64; the bytes are shuffled (byte 0 of
every sample, then byte 1, ...) and compressed with Zstandard (level 3, through pyarrow), which
on smooth signals compresses the slowly varying high bytes almost away.  On the sample's
10-digit CSV records: 2.0x smaller than float64, 2.7x smaller than the CSV text, 0.5 ms to pack
a 6 s record (zlib level 6: 2.1x, 5 ms).  Reading back gives the float64 arrays bit for
bit; the store checks them against the hash before any use.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["CODEC", "pack_columns", "unpack_columns"]

#: the codec name written with every packed record (a later codec gets a new name)
CODEC = "shuffle-zstd/1"


def _codec():
    # deferred for start-up time: pyarrow
    import pyarrow as pa

    return pa.Codec("zstd", compression_level=3)


def _shuffle(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a.view(np.uint8).reshape(len(a), a.itemsize).T).tobytes()


def _unshuffle(b: bytes, dtype: str, n: int) -> np.ndarray:
    size = np.dtype(dtype).itemsize
    return np.frombuffer(b, dtype=np.uint8).reshape(size, n).T.copy().view(dtype).reshape(n)


def pack_columns(columns: dict[str, np.ndarray]) -> tuple[bytes, list[dict[str, Any]]]:
    """Pack named float64 columns of one length.

    Returns
    -------
    (data, layout) : the compressed bytes, and per column ``{"name", "dtype", "n", "nbytes"}``
        (``dtype`` ``"<f4"`` or ``"<f8"``: which precision was lossless)
    """
    parts, layout = [], []
    for name, values in columns.items():
        a = np.ascontiguousarray(np.asarray(values, dtype="<f8"))
        with np.errstate(over="ignore", invalid="ignore"):  # a value beyond float32's range: float64 then
            f4 = a.astype("<f4")
        lossless32 = bool(np.array_equal(f4.astype("<f8"), a) and np.array_equal(np.signbit(f4), np.signbit(a)))
        stored = f4 if lossless32 else a
        raw = _shuffle(stored)
        parts.append(raw)
        layout.append({"name": name, "dtype": stored.dtype.str, "n": int(len(a)), "nbytes": len(raw)})
    return _codec().compress(b"".join(parts), asbytes=True), layout


def unpack_columns(data: bytes, layout: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """The float64 columns :func:`pack_columns` packed, exactly."""
    size = sum(int(c["nbytes"]) for c in layout)
    raw = _codec().decompress(data, decompressed_size=size, asbytes=True)
    out, pos = {}, 0
    for col in layout:
        chunk = raw[pos:pos + col["nbytes"]]
        pos += col["nbytes"]
        out[col["name"]] = _unshuffle(chunk, col["dtype"], col["n"]).astype("<f8")
    if pos != len(raw):
        raise ValueError(f"packed record holds {len(raw)} bytes, its layout {pos}")
    return out
