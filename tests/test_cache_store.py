"""CacheStore + Ledger: create-then-fill, commit protocol, leases, manifest, bad writes."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from pvi_pipeline.cache.ledger import Ledger
from pvi_pipeline.cache.store import CacheStore, LeaseLost
from pvi_pipeline.cache.synthetic import (
    make_synthetic_store,
    synthetic_arrays,
    synthetic_layout,
    synthetic_units,
)
from pvi_pipeline.errors import UserError


def _empty(tmp_path, **kw):
    layout = synthetic_layout(**kw)
    return CacheStore.create(
        tmp_path / "s.zarr", layout, {"state": {}, "action": {}}, synthetic_units(3)
    ), layout


def test_layout_on_disk_is_plain_zarr(tmp_path):
    import zarr

    store = make_synthetic_store(tmp_path / "s.zarr", num_episodes=2)
    root = zarr.open_group(str(store.path), mode="r")
    assert root.attrs["fingerprint"] == store.fingerprint and root.attrs["schema_version"] == 1
    arr = zarr.open_array(str(store.path / "vjepa2" / "ep_00_000001"), mode="r")
    assert arr.dtype == np.uint16 and arr.attrs["logical_dtype"] == "bfloat16" and arr.chunks == (1, 12, 8)
    files = sorted(os.listdir(store.path / "vjepa2" / "ep_00_000001"))
    assert files == ["c.0.0.0", "zarr.json"]  # the unit's 8 samples in one shard file (<= 1024 each)
    assert os.listdir(store.path / "state" / "ep_00_000001") in (
        ["c.0.0", "zarr.json"],
        ["zarr.json", "c.0.0"],
    )
    assert store.manifest().num_rows == 5 + 8


def test_bf16_bits_are_stored_not_cast(tmp_path):
    import torch

    store, layout = _empty(tmp_path)
    unit = store.units()[0]
    arrays = synthetic_arrays(layout, unit)
    big = torch.full((unit.num_samples, 12, 8), 70000.0, dtype=torch.bfloat16)  # > fp16 max
    arrays["vjepa2"] = big.view(torch.int16).numpy().view(np.uint16)
    store.write_unit(unit, arrays)
    back = store.read_unit(unit.id, ["vjepa2"])["vjepa2"]
    assert torch.equal(torch.from_numpy(back.view(np.int16)).view(torch.bfloat16), big)


def test_compressed_store_reads_the_same(tmp_path):
    a = make_synthetic_store(tmp_path / "raw.zarr", num_episodes=1)
    b = make_synthetic_store(tmp_path / "zstd.zarr", num_episodes=1, compress=True)
    assert a.fingerprint != b.fingerprint
    assert np.array_equal(a.read_unit("00_000000")["vjepa2"], b.read_unit("00_000000")["vjepa2"])
    assert "blosc" in (b.path / "vjepa2" / "ep_00_000000" / "zarr.json").read_text()


def test_reopen_same_fingerprint_refuse_other(tmp_path):
    store, layout = _empty(tmp_path)
    again = CacheStore.create(store.path, layout, {}, synthetic_units(3))
    assert again.fingerprint == store.fingerprint
    other = synthetic_layout(aux={"vjepa2": ((12, 8), "float32")})
    with pytest.raises(UserError, match="other settings"):
        CacheStore.create(store.path, other, {}, synthetic_units(3))
    replaced = CacheStore.create(store.path, other, {}, synthetic_units(3), overwrite=True)
    assert replaced.fingerprint == other.fingerprint()


def test_wrong_shapes_are_rejected_and_nothing_is_published(tmp_path):
    store, layout = _empty(tmp_path)
    unit = store.units()[0]
    arrays = synthetic_arrays(layout, unit)
    arrays["state"] = arrays["state"][:, :7]
    with pytest.raises(ValueError, match="feature state"):
        store.write_unit(unit, arrays)
    assert not store.is_committed(unit.id)
    assert [e for e in os.listdir(store.path / "vjepa2") if e != "zarr.json"] == []


def test_uncommitted_unit_is_invisible_and_cleared(tmp_path):
    store, layout = _empty(tmp_path)
    unit = store.units()[1]
    store.write_unit(unit, synthetic_arrays(layout, unit))
    store.ledger.done_path(unit.id).unlink()  # crash between rename and marker
    (store.path / "vjepa2" / f".tmp-ep_{unit.id}-deadbeef").mkdir()  # and a torn temp folder
    assert not store.is_committed(unit.id)
    assert store.rebuild_manifest().num_rows == 0
    store.clear_unit(unit.id)
    assert [e for e in os.listdir(store.path / "vjepa2") if e != "zarr.json"] == []


def test_lease_claim_takeover_and_lost_commit(tmp_path):
    store, layout = _empty(tmp_path)
    a = Ledger(store.path, timeout_s=0.5)
    b = Ledger(store.path, timeout_s=0.5)
    lease = a.claim("00_000000")
    assert lease is not None and b.claim("00_000000") is None
    lease.renew()
    assert b.claim("00_000000") is None
    old = time.time() - 5
    os.utime(lease.path, (old, old))
    taken = b.claim("00_000000")
    assert taken is not None and taken.generation == 1 and not lease.is_current()
    assert a.claim("00_000000") is None  # the new holder is fresh
    unit = store.units()[0]
    with pytest.raises(LeaseLost):
        store.write_unit(unit, synthetic_arrays(layout, unit), lease=lease)
    assert not store.is_committed(unit.id)
    store.write_unit(unit, synthetic_arrays(layout, unit), lease=taken)
    taken.release()
    assert store.is_committed(unit.id) and a.claimed() == {}


def test_disk_full_while_claiming_leaves_no_lease(tmp_path, monkeypatch):
    """ENOSPC while writing a claim: the error names the lease path, and no empty lease is left
    that would read as a live holder for the whole --lease-timeout."""
    import errno
    import json

    store, _ = _empty(tmp_path)
    ledger = Ledger(store.path, timeout_s=600)

    def disk_full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    with monkeypatch.context() as m:
        m.setattr(json, "dump", disk_full)
        with pytest.raises(OSError, match=r"lease of 00_000003.*g000000\.json"):
            ledger.claim("00_000003")
    assert os.listdir(ledger.root / "leases" / "00_000003") == []  # no lease, no temp file
    assert ledger.claim("00_000003") is not None  # claimable at once, not after 600 s


def test_unreadable_lease_is_taken_over_at_once(tmp_path):
    """A 0-byte lease (left by an older version that created the file before writing it) holds
    nothing: it is taken over without waiting for the timeout."""
    store, _ = _empty(tmp_path)
    folder = store.ledger.root / "leases" / "00_000004"
    folder.mkdir(parents=True)
    (folder / "g000000.json").touch()
    taken = Ledger(store.path, timeout_s=600).claim("00_000004")
    assert taken is not None and taken.generation == 1


def test_exclusive_claim_under_contention(tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    store, _ = _empty(tmp_path)
    ledgers = [Ledger(store.path) for _ in range(8)]
    with ThreadPoolExecutor(8) as pool:
        got = list(pool.map(lambda lg: lg.claim("00_000002"), ledgers))
    assert sum(g is not None for g in got) == 1


def test_failed_marker_and_status(tmp_path):
    from pvi_pipeline.cache.status import store_status

    store, layout = _empty(tmp_path)
    u0 = store.units()[0]
    store.write_unit(u0, synthetic_arrays(layout, u0))
    store.ledger.mark_failed("00_000001", "episode 1, file x.mp4, field observation.images.cam_high: corrupt")
    held = store.ledger.claim("00_000002")
    text = store_status(store.path)
    assert "1 done, 1 claimed, 1 failed, 0 pending" in text and "x.mp4" in text
    held.release()


def test_streamed_writes_need_every_sample(tmp_path):
    store, layout = _empty(tmp_path)
    unit = store.units()[0]
    arrays = synthetic_arrays(layout, unit)
    rest = {k: v for k, v in arrays.items() if k != "vjepa2"}
    partial = store.unit_writer(unit)
    partial.write("vjepa2", 0, arrays["vjepa2"][:2])  # samples 2.. never arrive
    with pytest.raises(ValueError, match="never written"):
        partial.commit(rest)
    assert not store.is_committed(unit.id)
    assert [e for e in os.listdir(store.path / "vjepa2") if e != "zarr.json"] == []
    writer = store.unit_writer(unit)
    n = unit.num_samples
    writer.write("vjepa2", 3, arrays["vjepa2"][3:])  # blocks in any order
    writer.write("vjepa2", 0, arrays["vjepa2"][:3])
    marker = writer.commit(rest)
    assert store.is_committed(unit.id) and marker["num_samples"] == n
    back = store.read_unit(unit.id)
    assert all(np.array_equal(back[k], arrays[k]) for k in arrays)


@pytest.mark.parametrize("streamed", [True, False])
def test_chunk_files_are_the_bytes_zarr_writes(tmp_path, streamed):
    """Large uncompressed features are written as chunk files directly (no zarr call per
    chunk); each file must be exactly what zarr itself writes for the same array. Here the
    chain of stores made before checksums (bytes only); with crc32c: test_cache_checksums.py."""
    import json

    import zarr

    store, layout = _empty(tmp_path, checksum="none", shard_samples=0)
    unit = store.units()[0]
    arrays = synthetic_arrays(layout, unit)
    rng = np.random.default_rng(0)
    arrays["vjepa2"] = rng.integers(0, 2**16, arrays["vjepa2"].shape, dtype=np.uint16)
    if streamed:
        writer = store.unit_writer(unit)
        writer.write("vjepa2", 2, arrays["vjepa2"][2:])
        writer.write("vjepa2", 0, arrays["vjepa2"][:2])
        writer.commit({k: v for k, v in arrays.items() if k != "vjepa2"})
    else:
        store.write_unit(unit, arrays)
    ours = store.path / "vjepa2" / "ep_00_000000"
    meta = json.loads((ours / "zarr.json").read_text())
    assert meta["codecs"] == [{"name": "bytes", "configuration": {"endian": "little"}}]
    theirs = zarr.create_array(
        store=str(tmp_path / "by_zarr"),
        shape=meta["shape"],
        chunks=meta["chunk_grid"]["configuration"]["chunk_shape"],
        dtype="uint16",
        fill_value=0,
        compressors=None,
        chunk_key_encoding={"name": "default", "separator": "."},
        zarr_format=3,
    )
    theirs[...] = arrays["vjepa2"]
    names = sorted(f for f in os.listdir(ours) if f != "zarr.json")
    assert names == sorted(f for f in os.listdir(tmp_path / "by_zarr") if f != "zarr.json")
    assert len(names) == unit.num_samples
    for name in names:
        assert (ours / name).read_bytes() == (tmp_path / "by_zarr" / name).read_bytes(), name
    assert np.array_equal(zarr.open_array(str(ours), mode="r")[...], arrays["vjepa2"])


def test_sweep_removes_what_killed_writers_left(tmp_path):
    """A lease left on a committed unit by a holder that died, and an old marker temp file, are
    swept; a live holder's lease on a pending unit is not."""
    import json
    import socket
    import subprocess
    import sys

    store, layout = _empty(tmp_path)
    u0 = store.units()[0]
    store.write_unit(u0, synthetic_arrays(layout, u0))
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    leftover = store.ledger.root / "leases" / u0.id / "g000000.json"
    leftover.parent.mkdir(parents=True)
    leftover.write_text(
        json.dumps({"host": socket.gethostname(), "pid": int(dead.stdout), "time": 0, "generation": 0})
    )
    marker_tmp = store.ledger.root / "done" / ".00_000001.json.1234-abcd.tmp"
    marker_tmp.write_text("{")
    os.utime(marker_tmp, (time.time() - 3600,) * 2)
    live = store.ledger.claim("00_000002")

    assert store.sweep_litter() == 2
    assert not leftover.parent.exists() and not marker_tmp.exists()
    assert live.is_current() and live.path.exists()
