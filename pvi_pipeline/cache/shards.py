"""Shard files of the large features, written and read directly in zarr v3's sharding format.

One shard file holds `S` samples of one (feature, unit) array: the samples' encoded chunks one
after another, then the shard index, `S` pairs (offset, nbytes) as little-endian uint64
(2**64 - 1 for a chunk never written) followed by the index's crc32c, as zarr's
`ShardingCodec(index_location="end")` with its default index codecs writes it. Plain zarr reads
these files; `tests/test_cache_shards.py` compares them with zarr's own, byte for byte.

Why not through zarr: zarr writes a shard whole (a partial write reads and rewrites it), while
extract streams batches; and a zarr read of one sample opens the shard through its event loop.
Here a sample read is one `pread` of the index (cached per file) and one of the sample's bytes.

    with ShardWriter(path, samples_per_shard) as shard:   # in the unit's temp folder
        shard.add(k, encode_chunk(sample, ...))            # the k-th sample of the shard, any order
    data = INDEX_CACHE.read(path, k, samples_per_shard)    # its encoded chunk, ValueError if damaged
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

from pvi_pipeline.cache.integrity import CRC32C_BYTES, crc32c_trailer

EMPTY = 2**64 - 1  # zarr's (offset, nbytes) of a chunk that is not in the shard


def index_nbytes(samples_per_shard: int) -> int:
    return samples_per_shard * 16 + CRC32C_BYTES


class ShardIndexError(ValueError):
    """The shard's index is damaged: every sample of the shard is unreadable."""


class ShardWriter:
    """Appends encoded chunks to one new shard file; `close` writes the index after them."""

    def __init__(self, path: Path, samples_per_shard: int):
        self.path = path
        self.index = np.full((samples_per_shard, 2), EMPTY, dtype="<u8")
        self._file = open(path, "wb")  # noqa: SIM115 (closed by close(), kept open across batches)
        self._offset = 0

    def add(self, k: int, chunk: list[bytes | memoryview]) -> None:
        """Chunk `k` of the shard, as its encoded buffers (written one after the other)."""
        nbytes = 0
        for part in chunk:
            nbytes += self._file.write(part)
        self.index[k] = (self._offset, nbytes)
        self._offset += nbytes

    def close(self) -> None:
        if self._file.closed:
            return
        index = self.index.tobytes()
        self._file.write(index)
        self._file.write(crc32c_trailer(index))
        self._file.close()

    def discard(self) -> None:
        """Close without an index (the temp folder that holds it is being removed)."""
        self._file.close()

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ShardIndexCache:
    """Shard indexes read once per file version and kept (LRU), shared by reader threads.

    A file is known by (path, inode, size, mtime): a unit extracted again is a new file, so its
    old index is never used for it."""

    def __init__(self, max_entries: int = 4096):
        self._indexes: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()
        self.max_entries = max_entries

    def read(self, path: Path, k: int, samples_per_shard: int) -> bytes:
        """The encoded chunk of sample `k` of the shard at `path`. FileNotFoundError if the file
        is gone; ShardIndexError if its index is damaged; ValueError if the sample's entry is."""
        fd = os.open(path, os.O_RDONLY)
        try:
            st = os.fstat(fd)
            key = (str(path), st.st_ino, st.st_size, st.st_mtime_ns)
            with self._lock:
                index = self._indexes.get(key)
                if index is not None:
                    self._indexes.move_to_end(key)
            if index is None:
                index = read_index(fd, st.st_size, samples_per_shard)
                with self._lock:
                    self._indexes[key] = index
                    while len(self._indexes) > self.max_entries:
                        self._indexes.popitem(last=False)
            offset, nbytes = (int(v) for v in index[k])
            if offset == EMPTY:
                raise ValueError(f"has no chunk for sample {k} of the shard (never written)")
            data = os.pread(fd, nbytes, offset)
        finally:
            os.close(fd)
        if len(data) != nbytes:
            raise ValueError(f"is truncated: sample {k}'s {nbytes} bytes at {offset} are not all there")
        return data


def read_index(fd: int, size: int, samples_per_shard: int) -> np.ndarray:
    """The checked (offset, nbytes) index of an open shard file of `size` bytes."""
    n = index_nbytes(samples_per_shard)
    if size < n:
        raise ShardIndexError(f"is truncated: {size} bytes, shorter than its {n}-byte shard index")
    tail = os.pread(fd, n, size - n)
    stored, body = tail[-CRC32C_BYTES:], tail[:-CRC32C_BYTES]
    if crc32c_trailer(body) != stored:
        raise ShardIndexError(
            "its shard index fails its crc32c checksum (the file was cut, padded or changed after "
            "it was written)"
        )
    index = np.frombuffer(body, dtype="<u8").reshape(samples_per_shard, 2)
    used = index[:, 0] != EMPTY
    ends = index[used, 0] + index[used, 1]
    if len(ends) and int(ends.max()) > size - n:
        raise ShardIndexError("its shard index points past the samples' bytes")
    return index


INDEX_CACHE = ShardIndexCache()
