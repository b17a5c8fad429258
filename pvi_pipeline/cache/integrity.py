"""Checks on what is read from a cache store: chunk files that are missing, truncated or do not
decode, and feature values no encoder gives (NaN, inf, or beyond ±VALUE_LIMIT).

Zarr reads a deleted chunk file as the fill value and, for blosc chunks, may decode a truncated
one from whatever memory follows it; `decode_chunk` reads the file itself and checks its size,
so both become errors that name the file. Checksums of the bytes are the cache layout's job;
these checks catch what changes a sample's size or puts impossible numbers in it, such as a
flipped exponent bit (which turns a value below 2 in magnitude into one above 1e8).

    values = decode_chunk(array, path.read_bytes())   # ValueError saying what is wrong
    rows = bad_rows(values, "bfloat16")               # indices of samples with bad numbers
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np

# No encoder, VLM or robot value comes near this (layer-normed features are O(10), LLM hidden
# states O(1e4) at most); a flipped exponent bit, or a NaN fill, goes past it.
VALUE_LIMIT = 1e8

# logical dtype -> (unsigned integer of the same width, bits of VALUE_LIMIT). For IEEE floats the
# magnitude bits (sign cleared) order like the values, and NaN and inf sort above every finite
# value: one integer comparison finds NaN, inf and huge values at once.
_FLOAT32_LIMIT = int(np.float32(VALUE_LIMIT).view(np.uint32))
_BITS: dict[str, tuple[Any, int]] = {
    "float32": (np.uint32, _FLOAT32_LIMIT),
    "bfloat16": (np.uint16, _FLOAT32_LIMIT >> 16),  # bf16 is the top half of a float32
    "float16": (np.uint16, 0x7BFF),  # float16's largest finite value (65504)
    "float64": (np.uint64, int(np.float64(VALUE_LIMIT).view(np.uint64))),
}

BLOSC_HEADER = 16  # version, versionlz, flags, typesize, nbytes, blocksize, cbytes (uint32 LE)


def bad_rows(values: np.ndarray, logical_dtype: str) -> np.ndarray:
    """Indices along axis 0 of the rows that hold NaN, inf or a magnitude above VALUE_LIMIT.

    `values` in the stored dtype (bf16 as its uint16 bits); non-float dtypes have none."""
    if logical_dtype not in _BITS or values.size == 0:
        return np.zeros(0, dtype=np.int64)
    uint, limit = _BITS[logical_dtype]
    magnitude = np.ascontiguousarray(values).view(uint) & uint(np.iinfo(uint).max >> 1)
    return np.flatnonzero((magnitude > limit).reshape(len(values), -1).any(axis=1))


def has_bad_values(sample: np.ndarray, logical_dtype: str) -> bool:
    """True if one sample (any shape, stored dtype) holds NaN, inf or a value beyond VALUE_LIMIT."""
    return len(bad_rows(sample[None], logical_dtype)) > 0


def decode_chunk(array: Any, data: bytes) -> np.ndarray:
    """The values of one chunk file of a zarr array (one sample of a large feature), checked.

    Plain little-endian bytes and blosc chunks (the two kinds the store writes) are read here,
    their size checked against the chunk's; ValueError says what is wrong."""
    from zarr.codecs import BloscCodec, BytesCodec

    shape = tuple(array.chunks)
    dtype = np.dtype(array.dtype).newbyteorder("<")
    expected = int(np.prod(shape)) * dtype.itemsize
    codecs = array.metadata.codecs
    plain = codecs and isinstance(codecs[0], BytesCodec) and codecs[0].endian.value == "little"
    if plain and len(codecs) == 2 and isinstance(codecs[1], BloscCodec):
        data = _unblosc(data, expected)
    elif not (plain and len(codecs) == 1):
        raise ValueError(f"codecs {codecs} are not ones this store writes")
    if len(data) != expected:
        raise ValueError(f"is truncated or padded: {len(data)} bytes, a chunk has {expected}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _unblosc(data: bytes, expected: int) -> bytes:
    """Blosc-decompress one chunk after checking that the file holds all its header announces
    (blosc would read past a truncated buffer)."""
    import numcodecs.blosc

    if len(data) < BLOSC_HEADER:
        raise ValueError(f"is truncated: {len(data)} bytes, shorter than a blosc header")
    nbytes, _blocksize, cbytes = struct.unpack_from("<III", data, 4)
    if cbytes != len(data):
        raise ValueError(f"is truncated or padded: {len(data)} bytes, its blosc header says {cbytes}")
    if nbytes != expected:
        raise ValueError(f"does not decode: its blosc header says {nbytes} bytes, a chunk has {expected}")
    try:
        return numcodecs.blosc.decompress(data)
    except RuntimeError as err:
        raise ValueError(f"does not decode ({err})") from err
