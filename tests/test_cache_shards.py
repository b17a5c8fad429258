"""Issue #32 item 2: the large features are sharded (`layout.shard_samples` samples of one unit per
file, zarr v3's sharding format written directly); a sample read reads only its own bytes; damage
to a shard is named; stores made before shards read and continue as they did."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr

from pvi_pipeline import cli
from pvi_pipeline.cache import shards
from pvi_pipeline.cache.store import CacheStore
from pvi_pipeline.cache.synthetic import (
    make_synthetic_store,
    synthetic_arrays,
    synthetic_layout,
    synthetic_units,
)
from pvi_pipeline.errors import USER_ERROR_EXIT_CODE, UserError

AUX = {"vjepa2": ((12, 8), "bfloat16")}
LENGTHS = [6, 8, 7]
UNIT = "00_000001"  # 8 samples


def _store(path: Path, **kw) -> CacheStore:
    kw.setdefault("shard_samples", 3)  # 8 samples: shards of rows 0-2, 3-5, 6-7
    return make_synthetic_store(path, num_episodes=3, lengths=LENGTHS, aux=AUX, **kw)


def _shard(store: CacheStore, feature: str, shard: int, unit: str = UNIT) -> Path:
    return store.path / feature / f"ep_{unit}" / f"c.{shard}.0.0"


def _entry(path: Path, k: int, per_shard: int) -> tuple[int, int]:
    """(offset, nbytes) of sample k of a shard file, from its index."""
    tail = path.read_bytes()[-shards.index_nbytes(per_shard) : -4]
    offset, nbytes = np.frombuffer(tail, dtype="<u8").reshape(per_shard, 2)[k]
    return int(offset), int(nbytes)


def _flip(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x01  # the lowest mantissa bit: a plausible value, only a checksum sees it
    path.write_bytes(bytes(data))


def _verify(path: Path, capsys) -> tuple[int, str]:
    capsys.readouterr()
    rc = cli.run(["status", str(path), "--verify"])
    captured = capsys.readouterr()
    return rc, captured.out + captured.err


# -- the format: zarr's own ---------------------------------------------------------------------


@pytest.mark.parametrize("streamed", [True, False])
def test_shard_files_are_the_bytes_zarr_writes(tmp_path, streamed):
    from zarr.codecs import Crc32cCodec

    layout = synthetic_layout(aux=AUX, shard_samples=3)
    store = CacheStore.create(tmp_path / "s.zarr", layout, {}, synthetic_units(2, [8, 5]))
    unit = store.units()[0]
    arrays = synthetic_arrays(layout, unit)
    arrays["vjepa2"] = np.random.default_rng(0).integers(0, 2**16, arrays["vjepa2"].shape, dtype=np.uint16)
    if streamed:  # batches that cross shard boundaries
        writer = store.unit_writer(unit)
        writer.write("vjepa2", 0, arrays["vjepa2"][:4])
        writer.write("vjepa2", 4, arrays["vjepa2"][4:])
        writer.commit({k: v for k, v in arrays.items() if k != "vjepa2"})
    else:
        store.write_unit(unit, arrays)
    ours = store.path / "vjepa2" / f"ep_{unit.id}"
    meta = json.loads((ours / "zarr.json").read_text())
    theirs = zarr.create_array(
        store=str(tmp_path / "by_zarr"),
        shape=meta["shape"],
        chunks=(1, 12, 8),
        shards=(3, 12, 8),
        dtype="uint16",
        fill_value=0,
        compressors=[Crc32cCodec()],
        chunk_key_encoding={"name": "default", "separator": "."},
        zarr_format=3,
    )
    assert meta["codecs"] == json.loads((tmp_path / "by_zarr" / "zarr.json").read_text())["codecs"]
    theirs[...] = arrays["vjepa2"]
    names = sorted(f for f in os.listdir(ours) if f != "zarr.json")
    assert names == ["c.0.0.0", "c.1.0.0", "c.2.0.0"]  # ceil(8 / 3) files instead of 8
    assert names == sorted(f for f in os.listdir(tmp_path / "by_zarr") if f != "zarr.json")
    for name in names:
        assert (ours / name).read_bytes() == (tmp_path / "by_zarr" / name).read_bytes(), name


@pytest.mark.parametrize("compress", [False, True])
def test_plain_zarr_and_the_store_read_the_same_values(tmp_path, compress):
    store = _store(tmp_path / "s.zarr", compress=compress)
    for unit in store.units():
        array = store.open_array("vjepa2", unit.id)
        rows = [store.read_sample("vjepa2", unit.id, r, array) for r in range(unit.num_samples)]
        expected = synthetic_arrays(store.layout, unit)["vjepa2"]
        assert np.array_equal(np.stack(rows), expected)
        assert np.array_equal(array[...], expected)  # plain zarr, through its sharding codec
        assert np.array_equal(store.read_unit(unit.id, ["vjepa2"])["vjepa2"], expected)


def test_a_sample_read_reads_only_its_bytes(tmp_path, monkeypatch):
    store = _store(tmp_path / "s.zarr", shard_samples=8)
    path = _shard(store, "vjepa2", 0)
    reads: list[tuple[int, int]] = []
    real = os.pread
    monkeypatch.setattr(shards.os, "pread", lambda fd, n, off: reads.append((n, off)) or real(fd, n, off))
    shards.INDEX_CACHE._indexes.clear()
    array = store.open_array("vjepa2", UNIT)
    store.read_sample("vjepa2", UNIT, 5, array)
    store.read_sample("vjepa2", UNIT, 6, array)
    size = path.stat().st_size
    index = shards.index_nbytes(8)
    assert reads == [(index, size - index), _entry(path, 5, 8)[::-1], _entry(path, 6, 8)[::-1]]
    assert sum(n for n, _ in reads[1:]) == 2 * (12 * 8 * 2 + 4)  # two samples' bytes + crc32c


def test_files_per_sample_count(tmp_path):
    store = make_synthetic_store(tmp_path / "s.zarr", num_episodes=1, lengths=[1500], aux=AUX)
    assert store.layout.shard_samples == 1024  # the default
    for feature in ("vjepa2", "vl_embs"):
        files = [f for f in os.listdir(store.path / feature / "ep_00_000000") if f != "zarr.json"]
        assert len(files) == 2  # 1500 samples in ceil(1500 / 1024) files


# -- damage is named ----------------------------------------------------------------------------


def test_a_flipped_byte_in_a_chunk_file_and_in_a_shard_are_both_named(tmp_path, capsys):
    """One byte of one sample changed: in a store with a file per sample, and in a sharded one."""
    per_sample = _store(tmp_path / "files.zarr", shard_samples=0)
    chunk = next((per_sample.path / "vjepa2" / f"ep_{UNIT}").glob("c.4.*"))
    _flip(chunk, 20)
    sharded = _store(tmp_path / "shards.zarr")
    shard = _shard(sharded, "vjepa2", 1)  # rows 3-5
    offset, _ = _entry(shard, 1, 3)  # row 4
    _flip(shard, offset + 20)
    for store, file in ((per_sample, chunk), (sharded, shard)):
        with pytest.raises(UserError) as err:
            store.read_unit(UNIT, ["vjepa2"])
        text = str(err.value)
        assert f"unit {UNIT} (episode 1 of synthetic), sample 4: vjepa2/ep_{UNIT}/{file.name}" in text, text
        assert "fails its crc32c checksum" in text, text
        rc, out = _verify(store.path, capsys)
        assert rc == USER_ERROR_EXIT_CODE and out.count("damaged:") == 1, out
        assert f"sample 4: vjepa2/ep_{UNIT}/{file.name} fails its crc32c" in out, out


@pytest.mark.parametrize("damage", ["index", "truncate", "delete"])
def test_a_damaged_shard_is_named_with_its_samples(tmp_path, capsys, damage):
    store = _store(tmp_path / "s.zarr")
    path = _shard(store, "vl_embs", 1)  # rows 3-5
    if damage == "index":
        _flip(path, path.stat().st_size - 10)
    elif damage == "truncate":
        path.write_bytes(path.read_bytes()[:-7])
    else:
        path.unlink()
    with pytest.raises(UserError) as err:
        store.read_sample("vl_embs", UNIT, 4)
    text = str(err.value)
    assert f"unit {UNIT} (episode 1 of synthetic), samples 3..5: vl_embs/ep_{UNIT}/c.1.0.0" in text, text
    assert ("missing" if damage == "delete" else "shard index") in text, text
    rc, out = _verify(store.path, capsys)
    assert rc == USER_ERROR_EXIT_CODE and out.count("damaged:") == 1, out  # one line for the shard


def test_a_unit_extracted_again_is_read_from_its_new_shard(tmp_path):
    """The index cache knows a file by inode, size and mtime: a redone unit is read afresh."""
    store = _store(tmp_path / "s.zarr", compress=True)  # compressed: the new offsets differ
    unit = store.units()[1]
    before = store.read_sample("vjepa2", UNIT, 4).copy()
    arrays = synthetic_arrays(store.layout, unit)
    arrays["vjepa2"][:] = np.arange(arrays["vjepa2"][0].size, dtype=np.uint16).reshape(12, 8)
    store.ledger.done_path(unit.id).unlink()
    store.write_unit(unit, arrays)
    after = store.read_sample("vjepa2", UNIT, 4)
    assert np.array_equal(after, arrays["vjepa2"][4]) and not np.array_equal(after, before)


def test_a_unit_killed_inside_a_shard_is_redone_byte_identical(tmp_path):
    """A writer killed after part of a unit reached its shard files leaves only a temp folder;
    the next writer (sweep, then the whole unit) gives the files an uninterrupted run gives."""
    reference = _store(tmp_path / "ref.zarr")
    store = CacheStore.create(tmp_path / "s.zarr", reference.layout, reference.stats, reference.units())
    for unit in store.units():
        arrays = synthetic_arrays(store.layout, unit)
        if unit.id == UNIT:
            killed = store.unit_writer(unit)
            killed.write("vjepa2", 0, arrays["vjepa2"][:5])  # shard 0 whole, shard 1 in part
            for shard in killed._shards.values():
                shard._file.flush()  # what the kernel has of a process killed now
            assert any(p.name.startswith(".tmp-") for p in (store.path / "vjepa2").iterdir())
            assert store.sweep_litter(min_age_s=0) >= 1
        store.write_unit(unit, arrays)
    store.rebuild_manifest()
    for feature in store.layout.features:
        ours, theirs = store.path / feature, reference.path / feature
        assert sorted(os.listdir(ours)) == sorted(os.listdir(theirs)), feature
        for name in (n for n in os.listdir(ours) if n.startswith("ep_")):
            for f in os.listdir(ours / name):
                assert (ours / name / f).read_bytes() == (theirs / name / f).read_bytes(), (feature, name, f)


# -- stores made before shards ------------------------------------------------------------------


def test_a_store_made_before_shards_keeps_its_fingerprint_and_layout(tmp_path):
    store = _store(tmp_path / "old.zarr", shard_samples=0)
    root = zarr.open_group(str(store.path), mode="r+")
    del root.attrs["shard_samples"]  # as such stores were written
    old = CacheStore.open(store.path)
    assert old.layout.shard_samples == 0 and old.layout.fingerprint() == old.fingerprint
    # today's settings (shards by default) continue it in its own layout, not refused
    today = synthetic_layout(num_episodes=3, aux=AUX)
    again = CacheStore.create(store.path, today, old.stats, synthetic_units(3, LENGTHS))
    unit = again.units()[2]
    again.ledger.done_path(unit.id).unlink()
    shutil.rmtree(again.path / "vjepa2" / f"ep_{unit.id}")
    again.write_unit(unit, synthetic_arrays(again.layout, unit))
    files = [f for f in os.listdir(again.path / "vjepa2" / f"ep_{unit.id}") if f != "zarr.json"]
    assert len(files) == unit.num_samples  # still a file per sample
    assert np.array_equal(
        again.read_unit(unit.id, ["vjepa2"])["vjepa2"], synthetic_arrays(again.layout, unit)["vjepa2"]
    )


@pytest.mark.parametrize("shard", [0, 3])
def test_extract_shard_samples_sets_the_files_and_status_says_so(tmp_path, capsys, shard):
    from _extract_fixtures import make_dataset

    dataset = make_dataset(tmp_path / "ds", episodes=1, length=7)
    out = tmp_path / "c.zarr"
    argv = ["extract", "--dataset", str(dataset), "--out", str(out), "--vlm", "none", "--frames", "2"]
    assert cli.run([*argv, "--shard-samples", str(shard)]) == 0
    files = sorted(f for f in os.listdir(out / "vjepa2" / "ep_00_000000") if f != "zarr.json")
    assert len(files) == (7 if shard == 0 else 3)  # 7 samples: a file each, or ceil(7 / 3)
    capsys.readouterr()
    assert cli.run(["status", str(out)]) == 0
    text = capsys.readouterr().out
    how = "one file per sample" if shard == 0 else "up to 3 samples per shard file"
    assert f"large-feature files: {len(files)} ({how}" in text, text
