"""Checks on what is read from a cache store: chunk files that are missing, truncated, changed
since they were written or do not decode, and feature values no encoder gives (NaN, inf, or
beyond ±VALUE_LIMIT).

Zarr reads a deleted chunk file as the fill value and, for blosc chunks, may decode a truncated
one from whatever memory follows it; `decode_chunk` reads the file itself and checks its size,
so both become errors that name the file. Chunk files of stores made since checksums end with
zarr v3's crc32c codec (4 bytes, little-endian, over the encoded bytes before them), which
`decode_chunk` checks on every read: any changed byte fails it. Stores made before have no
checksum; there the value check still catches what puts impossible numbers in a sample, such
as a flipped exponent bit (which turns a value below 2 in magnitude into one above 1e8).

    values = decode_chunk(array, path.read_bytes())   # ValueError saying what is wrong
    rows = bad_rows(values, "bfloat16")               # indices of samples with bad numbers
    f.write(encoded); f.write(crc32c_trailer(encoded))  # what zarr's crc32c codec appends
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
CRC32C_BYTES = 4  # zarr's crc32c codec: the checksum of the bytes before it, little-endian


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


def codec_chain(codecs: Any) -> tuple[bool, bool]:
    """(compressed, checksummed) of a large feature's codec chain, one of those the store writes:
    little-endian bytes, then blosc if compressed, then crc32c if checksummed. ValueError else.

    Of a sharded array, pass `chunk_codecs(array)`: its sharding codec's inner chain."""
    from zarr.codecs import BloscCodec, BytesCodec, Crc32cCodec

    codecs = list(codecs)
    # zarr's bytes codec has no endianness for 1-byte dtypes (quantized codes)
    endian = getattr(codecs[0], "endian", None) if codecs else None
    plain = (
        bool(codecs) and isinstance(codecs[0], BytesCodec) and (endian is None or endian.value == "little")
    )
    checksummed = plain and len(codecs) > 1 and isinstance(codecs[-1], Crc32cCodec)
    rest = codecs[1 : len(codecs) - checksummed] if plain else codecs
    compressed = plain and len(rest) == 1 and isinstance(rest[0], BloscCodec)
    if not plain or (rest and not compressed):
        raise ValueError(f"codecs {codecs} are not ones this store writes")
    return compressed, checksummed


def chunk_codecs(array: Any) -> list[Any]:
    """The codecs of one chunk (one sample) of a zarr array: its own chain, or, when the array is
    sharded, the inner chain of its sharding codec."""
    from zarr.codecs import ShardingCodec

    codecs = list(array.metadata.codecs)
    if len(codecs) == 1 and isinstance(codecs[0], ShardingCodec):
        return list(codecs[0].codecs)
    return codecs


# `extract --compress`: zstd level 1, byte shuffle of 2-byte items, 1 MiB blocks
BLOSC = {"cname": "zstd", "clevel": 1, "typesize": 2, "blocksize": 1 << 20}


def blosc_codec() -> Any:
    """The compressor of `extract --compress` as a zarr codec (`BLOSC`, byte shuffle)."""
    from zarr.codecs import BloscCodec

    return BloscCodec(shuffle="shuffle", **BLOSC)


def encode_chunk(sample: np.ndarray, compressed: bool, checksummed: bool) -> list[Any]:
    """The encoded buffers of one chunk, as the store's codec chain makes them: the sample's
    little-endian bytes, blosc'd with `blosc_codec()`'s settings if compressed, then their
    crc32c if checksummed. `sample` must be C-contiguous little-endian."""
    import numcodecs.blosc

    data: Any = sample.data
    if compressed:
        data = numcodecs.blosc.compress(
            sample.view(np.uint8),
            BLOSC["cname"].encode(),
            BLOSC["clevel"],
            numcodecs.blosc.SHUFFLE,
            BLOSC["blocksize"],
            typesize=BLOSC["typesize"],
        )
    return [data, crc32c_trailer(data)] if checksummed else [data]


def crc32c_trailer(encoded: Any) -> bytes:
    """The 4 bytes zarr's crc32c codec appends to a chunk's encoded bytes (any buffer)."""
    import google_crc32c

    return google_crc32c.value(encoded).to_bytes(CRC32C_BYTES, "little")


def decode_chunk(array: Any, data: bytes) -> np.ndarray:
    """The values of one chunk file of a zarr array (one sample of a large feature), checked.

    Checks, in order: the file's size (a chunk's bytes, or what its blosc header announces,
    plus the checksum), the crc32c checksum where the chain has one, then blosc's decoding.
    ValueError says what is wrong. The values are a read-only view of `data` (no copy)."""
    shape = tuple(array.chunks)
    dtype = np.dtype(array.dtype).newbyteorder("<")
    expected = int(np.prod(shape)) * dtype.itemsize
    compressed, checksummed = codec_chain(chunk_codecs(array))
    trailer = CRC32C_BYTES if checksummed else 0
    encoded = memoryview(data)[: max(0, len(data) - trailer)]
    if compressed:
        _check_blosc_size(encoded, len(data), trailer)
    elif len(data) != expected + trailer:
        raise ValueError(f"is truncated or padded: {len(data)} bytes, a chunk file has {expected + trailer}")
    if checksummed:
        _check_crc32c(encoded, data[-trailer:])
    if compressed:
        encoded = memoryview(_unblosc(encoded, expected))
    return np.frombuffer(encoded, dtype=dtype).reshape(shape)


def _check_crc32c(encoded: memoryview, stored: bytes) -> None:
    computed = crc32c_trailer(encoded)
    if computed != stored:
        raise ValueError(
            f"fails its crc32c checksum (stored {stored.hex()}, computed {computed.hex()}): "
            "its bytes changed after they were written"
        )


def _check_blosc_size(encoded: memoryview, file_size: int, trailer: int) -> None:
    """The file holds all its blosc header announces, and no more (blosc would read past a
    truncated buffer)."""
    if len(encoded) < BLOSC_HEADER:
        raise ValueError(f"is truncated: {file_size} bytes, shorter than a blosc header")
    _nbytes, _blocksize, cbytes = struct.unpack_from("<III", encoded, 4)
    if cbytes + trailer != file_size:
        raise ValueError(
            f"is truncated or padded: {file_size} bytes, its blosc header says {cbytes}"
            + (f" (+{trailer} of checksum)" if trailer else "")
        )


def _unblosc(encoded: memoryview, expected: int) -> bytes:
    """Blosc-decompress one chunk whose size `_check_blosc_size` has checked."""
    import numcodecs.blosc

    nbytes = struct.unpack_from("<I", encoded, 4)[0]
    if nbytes != expected:
        raise ValueError(f"does not decode: its blosc header says {nbytes} bytes, a chunk has {expected}")
    try:
        return numcodecs.blosc.decompress(encoded)
    except RuntimeError as err:
        raise ValueError(f"does not decode ({err})") from err
