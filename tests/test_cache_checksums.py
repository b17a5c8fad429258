"""Issue #32 item 3: every large-feature chunk file carries zarr's crc32c checksum, checked on
every read (loader, train, probe) and by `status --verify`; stores made before checksums read as
they did."""

from __future__ import annotations

import functools
import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest
import zarr
from _extract_fixtures import make_dataset

from pvi_pipeline import cli
from pvi_pipeline.cache.loader import CacheLoader
from pvi_pipeline.cache.store import CacheStore
from pvi_pipeline.cache.synthetic import (
    make_synthetic_store,
    synthetic_arrays,
    synthetic_layout,
    synthetic_units,
)
from pvi_pipeline.errors import USER_ERROR_EXIT_CODE, UserError

UNIT = "00_000001"  # episode 1: 8 samples in the stores below
LENGTHS = [6, 8, 7]
# the stores' large features: a bf16 encoder and float32 VLM embeddings
AUX = {"vjepa2": ((12, 8), "bfloat16")}
ITEMSIZE = {"vjepa2": 2, "vl_embs": 4}


def _store(path: Path, **kw) -> CacheStore:
    """A store with one chunk file per sample (shard_samples 0; tests/test_cache_shards.py has
    the same checks on shards)."""
    kw.setdefault("shard_samples", 0)
    return make_synthetic_store(path, num_episodes=3, lengths=LENGTHS, aux=AUX, **kw)


def _store_made_before_checksums(path: Path, **kw) -> CacheStore:
    """What the writer made before chunk checksums: the old codec chain (bytes, blosc with
    --compress) and root attributes without "checksum" (when this was written, every file but the
    ledger's equalled one made by that code, byte for byte)."""
    _store(path, checksum="none", **kw)
    _drop_checksum_attribute(path)
    return CacheStore.open(path)


def _drop_checksum_attribute(path: Path) -> None:
    """Root attributes as stores made before checksums had them (no "checksum", no "shard_samples")."""
    root = zarr.open_group(str(path), mode="r+")
    del root.attrs["checksum"]
    if "shard_samples" in root.attrs:
        del root.attrs["shard_samples"]


def _chunk(store: CacheStore, feature: str, row: int, unit: str = UNIT) -> Path:
    return next((store.path / feature / f"ep_{unit}").glob(f"c.{row}.*"))


def _mantissa_offset(path: Path, feature: str) -> int:
    """A byte of the middle value's mantissa (its lowest byte, little-endian)."""
    values = (path.stat().st_size - 4) // ITEMSIZE[feature]
    return (values // 2) * ITEMSIZE[feature]


def _flip(path: Path, offset: int) -> bytes:
    """Flip the lowest bit of one byte (offset may be negative); returns the new bytes."""
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x01
    path.write_bytes(bytes(data))
    return bytes(data)


def _read_every_sample(path: Path, **kw) -> None:
    loader = CacheLoader(path, aux=["vjepa2"], batch_size=4, seed=0, num_workers=1, **kw)
    try:
        for _ in range(-(-loader.num_samples // 4) + 1):
            next(loader)
    finally:
        loader.close()


def _named(text: str, store: CacheStore | None, feature: str, sample: int, unit: str = UNIT) -> None:
    """text names the store (unless None: a line under a header that does), unit, episode,
    sample and chunk file, and the checksum failure."""
    episode = int(unit.split("_")[1])
    assert store is None or str(store.path) in text, text
    assert f"unit {unit} (episode {episode} of synthetic), sample {sample}:" in text, text
    assert f"{feature}/ep_{unit}/c.{sample}." in text and "fails its crc32c checksum" in text, text


def _files(root: Path) -> dict[str, tuple[str, int]]:
    """Every file under root: content hash and mtime (to see that nothing was touched)."""
    out = {}
    for dirpath, _dirs, names in os.walk(root):
        for name in names:
            p = Path(dirpath) / name
            out[str(p.relative_to(root))] = (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
    return out


# -- the codec chain: written as zarr writes it, read by plain zarr --------------------------------


@pytest.mark.parametrize("streamed", [True, False])
def test_direct_writer_bytes_equal_zarrs_with_crc32c(tmp_path, streamed):
    from zarr.codecs import Crc32cCodec

    layout = synthetic_layout(aux=AUX, shard_samples=0)
    store = CacheStore.create(tmp_path / "s.zarr", layout, {}, synthetic_units(2))
    unit = store.units()[0]
    arrays = synthetic_arrays(layout, unit)
    arrays["vjepa2"] = np.random.default_rng(0).integers(0, 2**16, arrays["vjepa2"].shape, dtype=np.uint16)
    if streamed:
        writer = store.unit_writer(unit)
        writer.write("vjepa2", 2, arrays["vjepa2"][2:])
        writer.write("vjepa2", 0, arrays["vjepa2"][:2])
        writer.commit({k: v for k, v in arrays.items() if k != "vjepa2"})
    else:
        store.write_unit(unit, arrays)
    ours = store.path / "vjepa2" / f"ep_{unit.id}"
    meta = json.loads((ours / "zarr.json").read_text())
    assert meta["codecs"] == [{"name": "bytes", "configuration": {"endian": "little"}}, {"name": "crc32c"}]
    theirs = zarr.create_array(
        store=str(tmp_path / "by_zarr"),
        shape=meta["shape"],
        chunks=meta["chunk_grid"]["configuration"]["chunk_shape"],
        dtype="uint16",
        fill_value=0,
        compressors=[Crc32cCodec()],
        chunk_key_encoding={"name": "default", "separator": "."},
        zarr_format=3,
    )
    theirs[...] = arrays["vjepa2"]
    names = sorted(f for f in os.listdir(ours) if f != "zarr.json")
    assert names == sorted(f for f in os.listdir(tmp_path / "by_zarr") if f != "zarr.json")
    assert len(names) == unit.num_samples
    for name in names:
        assert (ours / name).read_bytes() == (tmp_path / "by_zarr" / name).read_bytes(), name


@pytest.mark.parametrize("compress", [False, True])
def test_plain_zarr_reads_and_checks_the_chunks(tmp_path, compress):
    store = _store(tmp_path / "c.zarr", compress=compress)
    meta = json.loads((store.path / "vl_embs" / f"ep_{UNIT}" / "zarr.json").read_text())
    codecs = [c["name"] for c in meta["codecs"]]
    assert codecs == (["bytes", "blosc", "crc32c"] if compress else ["bytes", "crc32c"])
    want = synthetic_arrays(store.layout, store.units()[1])
    array = zarr.open_array(str(store.path / "vl_embs" / f"ep_{UNIT}"), mode="r")
    np.testing.assert_array_equal(array[...], want["vl_embs"])
    _flip(_chunk(store, "vl_embs", 3), 20)
    with pytest.raises(ValueError, match="checksum"):
        zarr.open_array(str(store.path / "vl_embs" / f"ep_{UNIT}"), mode="r")[3]


# -- one flipped byte: the loader, train and probe name unit and sample ---------------------------


@pytest.mark.parametrize("feature", ["vjepa2", "vl_embs"])
@pytest.mark.parametrize("where", ["first byte", "a mantissa byte", "last data byte", "the checksum"])
def test_one_flipped_byte_stops_the_loader_naming_unit_and_sample(tmp_path, feature, where):
    store = _store(tmp_path / "c.zarr")
    path = _chunk(store, feature, 3)
    offset = {"first byte": 0, "a mantissa byte": _mantissa_offset(path, feature), "last data byte": -5}
    flipped = _flip(path, offset.get(where, -1))
    if where == "a mantissa byte":  # a plausible value: only the checksum can tell
        from pvi_pipeline.cache.integrity import has_bad_values

        values = np.frombuffer(flipped[:-4], dtype=store.layout.features[feature].dtype)
        assert not has_bad_values(values, store.layout.features[feature].logical_dtype)
    with pytest.raises(UserError) as err:
        _read_every_sample(store.path)
    _named(str(err.value), store, feature, 3)
    assert f"delete {store.ledger.done_path(UNIT)}" in str(err.value)


def test_a_flipped_byte_in_a_compressed_chunk_is_named(tmp_path):
    store = _store(tmp_path / "c.zarr", compress=True)
    path = _chunk(store, "vjepa2", 5)
    _flip(path, path.stat().st_size // 2)  # inside the compressed bytes
    with pytest.raises(UserError) as err:
        _read_every_sample(store.path)
    _named(str(err.value), store, "vjepa2", 5)


def test_train_stops_on_a_flipped_mantissa_byte_naming_unit_and_sample(tmp_path, capsys):
    store = _store(tmp_path / "c.zarr")
    path = _chunk(store, "vl_embs", 2)
    _flip(path, _mantissa_offset(path, "vl_embs"))
    steps = -(-sum(LENGTHS) // 4) + 1  # one epoch reads every sample
    argv = ["train", "--cache", store.path, "--method", "base", "--out", tmp_path / "run", "--steps", steps,
            "--batch-size", 4, "--checkpoint-every", 100, "--log-every", 1, "--threads", 1]  # fmt: skip
    rc = cli.run([str(a) for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == USER_ERROR_EXIT_CODE, err
    _named(err[-1], store, "vl_embs", 2)


def test_probe_stops_on_a_flipped_byte(tmp_path, capsys):
    store = make_synthetic_store(
        tmp_path / "p.zarr",
        num_episodes=5,
        lengths=[6] * 5,
        env_state_dim=2,
        aux={"vjepa2": ((4, 4), "float32")},
        shard_samples=0,
    )
    _flip(_chunk(store, "vjepa2", 4), 0)
    argv = ["probe", "--cache", store.path, "--target", "0", "--feature", "vjepa2", "--folds", "2"]
    assert cli.run([str(a) for a in argv]) == USER_ERROR_EXIT_CODE
    _named(capsys.readouterr().err.strip().splitlines()[-1], store, "vjepa2", 4)


# -- status --verify -------------------------------------------------------------------------------


def _verify(path: Path, capsys) -> tuple[int, str, str]:
    rc = cli.run(["status", str(path), "--verify"])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_verify_names_each_damaged_unit_and_sample_and_changes_nothing(tmp_path, capsys):
    store = _store(tmp_path / "c.zarr")
    damaged = [("vjepa2", UNIT, 3), ("vjepa2", UNIT, 6), ("vl_embs", "00_000002", 0)]
    for feature, unit, row in damaged:
        path = _chunk(store, feature, row, unit)
        _flip(path, _mantissa_offset(path, feature))
    before = _files(store.path)
    rc, out, err = _verify(store.path, capsys)
    assert rc == USER_ERROR_EXIT_CODE, err
    lines = [line for line in out.splitlines() if line.strip().startswith("damaged:")]
    assert len(lines) == len(damaged), out
    assert out.splitlines()[-len(damaged) - 1].startswith(f"verify {store.path}: 3 committed units"), out
    for line, (feature, unit, row) in zip(lines, damaged, strict=True):
        _named(line, None, feature, row, unit)
    last = err.strip().splitlines()[-1]
    assert "3 damaged file(s) in 2 of 3 committed units (00_000001, 00_000002" in last, last
    assert str(store.ledger.done_path(UNIT)) in last and str(store.ledger.done_path("00_000002")) in last
    assert "verify" in err  # the progress bar
    assert _files(store.path) == before


@pytest.mark.parametrize("checksum", ["crc32c", "none"])
def test_verify_reads_the_small_features_too(tmp_path, capsys, checksum):
    """A damaged frame_index shard and a deleted chunk file are named: by the shard's crc32c, or
    in a store made before checksums (no crc32c on its bytes) by the done marker."""
    store = _store(tmp_path / "c.zarr", checksum=checksum)
    shard = next((store.path / "frame_index" / f"ep_{UNIT}").glob("c.*"))
    _flip(shard, 3 * 8 + 2)  # sample 3's int64
    _chunk(store, "vl_embs", 5, "00_000000").unlink()
    rc, out, _ = _verify(store.path, capsys)
    assert rc == USER_ERROR_EXIT_CODE
    if checksum == "crc32c":
        said = f"unit {UNIT} (episode 1 of synthetic): frame_index/ep_{UNIT}/{shard.name} fails its crc32c"
    else:
        said = f"unit {UNIT} (episode 1 of synthetic), sample 3: frame_index/ep_{UNIT} says frame_index"
    assert said in out, out
    assert "unit 00_000000 (episode 0 of synthetic), sample 5: vl_embs/ep_00_000000/c.5.0.0 is missing" in out


def test_intact_store_verifies_clean(tmp_path, capsys):
    store = _store(tmp_path / "c.zarr", compress=True)
    rc, out, err = _verify(store.path, capsys)
    assert rc == 0, err
    assert "chunk checksums: crc32c" in out
    files = sum(n * 2 + 7 for n in LENGTHS)  # 2 large features, 7 small ones
    assert f"3 committed units, {files} chunk and shard files read, all intact (crc32c checksums" in out, out


def test_verify_of_a_run_directory_is_refused(tmp_path, capsys):
    (tmp_path / "config.json").write_text("{}")
    rc, _, err = _verify(tmp_path, capsys)
    assert rc == USER_ERROR_EXIT_CODE and "is a run directory" in err, err


# -- stores made before checksums ------------------------------------------------------------------


@pytest.mark.parametrize("compress", [False, True])
def test_a_store_made_before_checksums_reads_unchanged(tmp_path, capsys, compress):
    store = _store_made_before_checksums(tmp_path / "old.zarr", compress=compress)
    assert store.layout.checksum == "none" and store.fingerprint == store.layout.fingerprint()
    codecs = json.loads((store.path / "vjepa2" / f"ep_{UNIT}" / "zarr.json").read_text())["codecs"]
    assert "crc32c" not in [c["name"] for c in codecs]
    want = synthetic_arrays(store.layout, store.units()[1])
    got = store.read_unit(UNIT, ["vjepa2", "vl_embs"])
    assert all(np.array_equal(got[k], want[k]) for k in got)
    _read_every_sample(store.path)
    rc, out, _ = _verify(store.path, capsys)
    assert rc == 0 and "chunk checksums: none" in out and "all intact (sizes, values)" in out, out
    path = _chunk(store, "vjepa2", 3)
    path.write_bytes(path.read_bytes()[:-3])  # its other checks still run
    rc, out, _ = _verify(store.path, capsys)
    assert rc == USER_ERROR_EXIT_CODE and f"sample 3: vjepa2/ep_{UNIT}/{path.name} is truncated" in out, out


def test_new_units_of_a_store_made_before_checksums_keep_its_chain(tmp_path):
    """Continuing an old store with today's settings (checksums on) is not refused, and the units
    it writes have the store's own chain, so one store never mixes two."""
    store = _store_made_before_checksums(tmp_path / "old.zarr")
    today = synthetic_layout(num_episodes=3, aux=AUX, shard_samples=0)
    assert today.checksum == "crc32c" and today.fingerprint() != store.fingerprint
    again = CacheStore.create(store.path, today, {}, synthetic_units(3, LENGTHS))
    assert again.fingerprint == store.fingerprint
    unit = again.units()[1]
    old_bytes = _chunk(again, "vjepa2", 3).read_bytes()
    again.ledger.done_path(unit.id).unlink()
    again.write_unit(unit, synthetic_arrays(again.layout, unit))
    assert _chunk(again, "vjepa2", 3).read_bytes() == old_bytes


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("ds") / "ds", episodes=2, length=6)


def test_extract_continues_a_store_made_before_checksums(tmp_path, capsys, dataset, monkeypatch):
    """The store is made by extract with the old chain (as extract made stores before), one unit
    is redone by today's extract: not refused, the same bytes, no checksum in that store."""
    from pvi_pipeline.cache import extraction
    from pvi_pipeline.schemas.cache import CacheLayout

    out = tmp_path / "old.zarr"
    argv = ["extract", "--dataset", str(dataset), "--out", str(out), "--vlm", "none", "--frames", "2"]
    with monkeypatch.context() as m:
        m.setattr(extraction, "CacheLayout", functools.partial(CacheLayout, checksum="none"))
        assert cli.run([*argv, "--shard-samples", "0"]) == 0  # and a file per sample, as then
    _drop_checksum_attribute(out)
    store = CacheStore.open(out)
    chunk = _chunk(store, "vjepa2", 2, "00_000001")
    intact = chunk.read_bytes()
    store.ledger.done_path("00_000001").unlink()
    capsys.readouterr()
    assert cli.run(argv) == 0, capsys.readouterr().err
    assert "1 units extracted now" in capsys.readouterr().out
    assert chunk.read_bytes() == intact
    assert "crc32c" not in (chunk.parent / "zarr.json").read_text()
    rc, out_text, _ = _verify(out, capsys)
    assert rc == 0 and "all intact (sizes, values)" in out_text, out_text


def test_extract_writes_checksummed_chunks(tmp_path, capsys, dataset):
    out = tmp_path / "new.zarr"
    argv = ["extract", "--dataset", str(dataset), "--out", str(out), "--vlm", "none", "--frames", "2"]
    assert cli.run(argv) == 0
    store = CacheStore.open(out)
    assert store.layout.checksum == "crc32c"
    assert zarr.open_group(str(out), mode="r").attrs["checksum"] == "crc32c"
    path = next((out / "vjepa2" / "ep_00_000000").glob("c.*"))  # the unit's shard file
    index = store.open_array("vjepa2", "00_000000").shards[0]
    offset = int(np.frombuffer(path.read_bytes()[-(index * 16 + 4) : -4], dtype="<u8")[2])  # sample 1
    _flip(path, offset + 4)
    rc, text, _ = _verify(out, capsys)
    assert rc == USER_ERROR_EXIT_CODE
    assert f"sample 1: vjepa2/ep_00_000000/{path.name} fails its crc32c checksum" in text, text
