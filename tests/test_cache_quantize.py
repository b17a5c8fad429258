"""Quantized storage of large cache features (cache/quantize.py): round trips within each type's
stated error, the on-disk layout, the loader's dequantization (CPU and on the device move), the
fingerprint, extract --storage, and stores made before it read exactly as before."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pvi_pipeline.cache import quantize as qz
from pvi_pipeline.cache.loader import CacheLoader, to_torch
from pvi_pipeline.cache.store import CacheStore
from pvi_pipeline.cache.synthetic import (
    make_synthetic_store,
    synthetic_arrays,
    synthetic_layout,
    synthetic_units,
)
from pvi_pipeline.errors import UserError
from pvi_pipeline.schemas import keys
from pvi_pipeline.schemas.cache import CacheLayout

TYPES = ["int8", "int8-g16", "fp8-e4m3", "int4-g32", "int4-g8"]


def _realish(rng, n=6, tokens=40, width=64) -> np.ndarray:
    """Tokens like a ViT's: per-token magnitudes over two decades, a few outlier channels, one
    token of zeros, one of tiny values."""
    x = rng.standard_normal((n, tokens, width)).astype(np.float32)
    x *= np.exp(rng.normal(0, 1.2, (n, tokens, 1))).astype(np.float32)
    x[..., [3, 41]] *= 20
    x[0, 0] = 0
    x[0, 1] *= 1e-5
    return x


def _roundtrip(x: np.ndarray, storage: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    codes, scales = qz.quantize(x, storage)
    back = qz.dequantize(torch.from_numpy(codes), torch.from_numpy(scales), storage).numpy()
    return codes, scales, back


@pytest.mark.parametrize("storage", TYPES)
@pytest.mark.parametrize("data", ["normal", "realish", "uniform-wide"])
def test_round_trip_is_within_the_stated_error(storage, data):
    rng = np.random.default_rng(7)
    x = {
        "normal": lambda: rng.standard_normal((4, 33, 64)).astype(np.float32),
        "realish": lambda: _realish(rng),
        "uniform-wide": lambda: rng.uniform(-3e4, 3e4, (3, 17, 64)).astype(np.float32),
    }[data]()
    codes, scales, back = _roundtrip(x, storage)
    s = qz.scheme(storage)
    group = s.group or x.shape[-1]
    assert codes.dtype == np.int8 and scales.dtype == np.float16
    assert codes.shape == (*x.shape[:-1], x.shape[-1] // (2 if s.kind == "int4" else 1))
    assert scales.shape == (*x.shape[:-1], x.shape[-1] // group)
    bound = qz.error_bound(x, scales, storage)
    err = np.abs(x - back)
    assert (err <= bound * (1 + 1e-5) + 1e-30).all(), float((err / np.maximum(bound, 1e-30)).max())
    # the bound is tight enough to mean something: int types reach at least 90 % of it
    if s.kind != "fp8":
        assert (err / np.maximum(bound, 1e-30)).max() > 0.9
    # scales were rounded up: no value needs a code past the range
    amax = np.abs(x.reshape(*x.shape[:-1], -1, group)).max(-1)
    assert (scales.astype(np.float32) * s.qmax >= amax).all()


def test_stated_bounds_in_closed_form():
    """The docs' bounds: int8 per token |err| <= max|x_token|/254 (up to float16 rounding of the
    scale), int4 <= max|x_group|/14, fp8 <= |x|/16 for values above the subnormal range."""
    x = _realish(np.random.default_rng(1))
    amax = np.abs(x).max(-1, keepdims=True)
    _, _, back = _roundtrip(x, "int8")
    assert (np.abs(x - back) <= amax / 254 * (1 + 2**-10) + 1e-30).all()
    _, _, back = _roundtrip(x, "int4-g32")
    gmax = np.repeat(np.abs(x.reshape(*x.shape[:-1], 2, 32)).max(-1), 32, -1)
    assert (np.abs(x - back) <= gmax / 14 * (1 + 2**-10) + 1e-30).all()
    _, _, back = _roundtrip(x, "fp8-e4m3")
    normal = np.abs(x) >= amax / 448 * 2**-6
    assert (np.abs(x - back)[normal] <= np.abs(x)[normal] / 16 * (1 + 1e-6)).all()


def test_int4_nibble_order_and_zero_tokens():
    x = np.array([[[-7, 7, 1, -1] + [0] * 28]], dtype=np.float32)  # one token, one group of 32
    codes, scales = qz.quantize(x, "int4-g32")
    assert float(scales[0, 0, 0]) == 1.0
    # channel 2k in the low nibble, 2k + 1 in the high one (two's complement)
    assert codes[0, 0, :2].view(np.uint8).tolist() == [0x79, 0xF1]
    z, zs = qz.quantize(np.zeros((2, 3, 64), np.float32), "int8")
    assert not z.any() and not zs.any()
    assert not qz.dequantize(torch.from_numpy(z), torch.from_numpy(zs), "int8").any()


def test_scales_that_overflow_float16_are_refused():
    with pytest.raises(ValueError, match="float16"):
        qz.quantize(np.full((1, 2, 64), 1e7, np.float32), "int8")


def test_bf16_blocks_quantize_from_their_bits():
    x = torch.randn(3, 5, 64).to(torch.bfloat16)
    bits = x.view(torch.int16).numpy().view(np.uint16)
    assert np.array_equal(qz.to_float32(bits, "bfloat16"), x.float().numpy())


def test_parse_the_storage_option():
    assert qz.parse_storage_option("int8") == {"*": "int8"}
    assert qz.parse_storage_option("vjepa2=int4, vl_embs=int8-g64") == {
        "vjepa2": "int4-g32",
        "vl_embs": "int8-g64",
    }
    assert qz.parse_storage_option("fp8,vjepa2=native") == {"*": "fp8-e4m3", "vjepa2": "plain"}
    assert qz.parse_storage_option("") == {}
    for bad in ("int3", "int8-g0", "=int8", "int8,int4"):
        with pytest.raises(UserError, match="--storage"):
            qz.parse_storage_option(bad)


def _quantized_layout(storage: str, **kw) -> CacheLayout:
    layout = synthetic_layout(aux={"vjepa2": ((12, 64), "bfloat16")}, vlm=((8, 32), "float32"), **kw)
    features = qz.apply_storage(layout.features, qz.parse_storage_option(storage))
    return layout.model_copy(update={"features": features})


def test_specs_layout_and_fingerprint():
    plain = synthetic_layout(aux={"vjepa2": ((12, 64), "bfloat16")}, vlm=((8, 32), "float32"))
    q = _quantized_layout("vjepa2=int4,vl_embs=int8")
    v, vs = q.features["vjepa2"], q.features["vjepa2.scale"]
    assert (v.shape, v.dtype, v.storage, v.decoded_dtype, v.tensor_shape, v.tensor_dtype) == (
        [12, 32],
        "int8",
        "int4-g32",
        "bfloat16",
        [12, 64],
        "bfloat16",
    )
    assert (vs.shape, vs.dtype, vs.storage, vs.large) == ([12, 2], "float16", "scale", True)
    assert q.features["vl_embs.scale"].shape == [8, 1]
    assert list(q.features)[:4] == ["vjepa2", "vjepa2.scale", "vl_embs", "vl_embs.scale"]
    # bytes: int4 codes 12*32 + fp16 scales 12*2*2 instead of 12*64*2 bf16
    assert q.features["vjepa2"].bytes_per_sample + vs.bytes_per_sample == 12 * 32 + 12 * 2 * 2
    prints = {_quantized_layout(s).fingerprint() for s in ["int8", "int8-g16", "fp8", "int4", "int4-g16"]}
    assert len(prints) == 5 and plain.fingerprint() not in prints
    # plain storage leaves no trace in the identity (stores made before keep their fingerprint)
    assert "storage" not in json.dumps(plain.identity_dict())
    assert _quantized_layout("native").fingerprint() == plain.fingerprint()
    with pytest.raises(UserError, match="groups of 48"):
        _quantized_layout("vjepa2=int8-g48")
    with pytest.raises(UserError, match="not large features"):
        _quantized_layout("state=int8")


def _quantized_store(path: Path, storage: str, **kw) -> tuple[CacheStore, dict]:
    """A synthetic store with `storage`, filled with the quantized synthetic arrays; returns it and
    the plain arrays (encoder dtype) of each unit."""
    plain = synthetic_layout(aux={"vjepa2": ((12, 64), "bfloat16")}, vlm=((8, 32), "float32"), **kw)
    layout = _quantized_layout(storage, **kw)
    units = synthetic_units(3)
    stats = {
        "state": {"min": [-2.0] * 14, "max": [2.0] * 14},
        "action": {"min": [-2.0] * 14, "max": [2.0] * 14},
    }
    store = CacheStore.create(path, layout, stats, units)
    originals = {}
    for u in units:
        arrays = synthetic_arrays(plain, u, 0)
        originals[u.id] = arrays
        store.write_unit(u, qz.encode_arrays(layout.features, arrays))
    store.rebuild_manifest()
    return store, originals


@pytest.mark.parametrize("storage", ["int8", "fp8", "vjepa2=int4,vl_embs=int8-g16"])
def test_loader_dequantizes_batches_within_the_bound(tmp_path, storage):
    store, originals = _quantized_store(tmp_path / "q.zarr", storage)
    assert store.verify_unit(store.units()[0].id) == []
    loader = CacheLoader([store.path], aux=["vjepa2"], batch_size=5, seed=3, num_workers=1)
    batch = next(loader)
    aux, vl = batch[keys.B_AUX]["vjepa2"], batch[keys.B_VL_EMBS]
    assert (aux.dtype, tuple(aux.shape), vl.dtype, tuple(vl.shape)) == (
        torch.bfloat16,
        (5, 12, 64),
        torch.float32,
        (5, 8, 32),
    )
    units = [store.units()[int(u)].id for u in loader.sources[0].sample_unit]
    rows = loader.sources[0].sample_row
    for j, (_, i) in enumerate(loader.samples(0)):
        want = originals[units[i]]
        for name, got in (("vjepa2", aux[j].float()), ("vl_embs", vl[j])):
            spec = store.layout.features[name]
            x = qz.to_float32(want[name][rows[i]], spec.decoded_dtype)
            scales = store.read_sample(qz.scale_name(name), units[i], int(rows[i]))
            bound = qz.error_bound(x, scales, spec.storage)
            if spec.decoded_dtype == "bfloat16":  # and the bf16 rounding of the dequantized value
                bound = bound + np.abs(x) / 128
            assert (np.abs(got.numpy() - x) <= bound * (1 + 1e-5) + 1e-30).all()
    # handed out quantized, dequantized by the trainer's device move: the same values
    from pvi_pipeline.training.loop import to_device

    raw = CacheLoader([store.path], aux=["vjepa2"], batch_size=5, seed=3, num_workers=1, dequantize=False)
    q = next(raw)
    assert isinstance(q[keys.B_AUX]["vjepa2"], qz.Quantized) and q[keys.B_AUX]["vjepa2"].shape == (5, 12, 64)
    moved = to_device(q, torch.device("cpu"))
    assert torch.equal(moved[keys.B_AUX]["vjepa2"], aux) and torch.equal(moved[keys.B_VL_EMBS], vl)
    assert torch.equal(moved[keys.B_STATE], batch[keys.B_STATE])
    loader.close()
    raw.close()


def test_scales_are_checksummed_and_value_checked(tmp_path):
    store, _ = _quantized_store(tmp_path / "q.zarr", "int8")
    unit = store.units()[1].id
    assert store.verify_unit(unit) == []
    folder = store.path / "vjepa2.scale" / f"ep_{unit}"
    chunk = sorted(f for f in folder.iterdir() if f.name != "zarr.json")[0]  # a chunk or shard file
    data = bytearray(chunk.read_bytes())
    data[0] ^= 0x01  # the first sample's first scale byte
    chunk.write_bytes(bytes(data))
    with pytest.raises(UserError, match="vjepa2.scale"):
        store.read_sample("vjepa2.scale", unit, 0)
    assert [e.unit for e in store.verify_unit(unit)] == [unit]


def test_caches_of_other_storage_types_are_not_mixed(tmp_path):
    a, _ = _quantized_store(tmp_path / "a.zarr", "int8")
    b, _ = _quantized_store(tmp_path / "b.zarr", "int4", identity="other")
    with pytest.raises(UserError, match="one storage type per feature"):
        CacheLoader([a.path, b.path], aux=["vjepa2"], batch_size=2)


@pytest.mark.parametrize("dtype", ["bfloat16", "float16", "float32"])
def test_stores_made_before_read_exactly_as_before(tmp_path, dtype):
    """A store whose root attributes have no "storage"/"decoded_dtype" (as every store made before
    quantized storage): same fingerprint, the loader gives the stored values bit for bit."""
    store = make_synthetic_store(
        tmp_path / "old.zarr", num_episodes=2, aux={"vjepa2": ((12, 8), dtype)}, vlm=((8, 16), dtype)
    )
    meta_path = store.path / "zarr.json"
    meta = json.loads(meta_path.read_text())
    for f in meta["attributes"]["features"].values():
        assert f.pop("storage") == "plain" and f.pop("decoded_dtype") is None
    meta_path.write_text(json.dumps(meta))
    old = CacheStore.open(store.path)
    assert old.fingerprint == old.layout.fingerprint() == store.layout.fingerprint()
    # the fingerprint this layout had before quantized storage existed (computed at commit
    # 6426d3b, before shards: shard_samples 0 leaves it out of the identity too)
    before = {"bfloat16": "9fbff213c1f60bf1", "float16": "d11bd7a30b43a3f5", "float32": "a203267cacc6a4cf"}
    layout = synthetic_layout(aux={"vjepa2": ((12, 8), dtype)}, vlm=((8, 16), dtype), shard_samples=0)
    assert layout.fingerprint() == before[dtype]
    assert all(not f.quantized for f in old.layout.features.values())
    old.check_layout(store.layout)  # a re-run with the same settings continues it
    loader = CacheLoader([old.path], aux=["vjepa2"], batch_size=4, seed=0, num_workers=1, dequantize=False)
    batch = next(loader)
    for j, (_, i) in enumerate(loader.samples(0)):
        unit = old.units()[int(loader.sources[0].sample_unit[i])]
        want = synthetic_arrays(old.layout, unit, 0)
        row = int(loader.sources[0].sample_row[i])
        for name, got in (("vjepa2", batch[keys.B_AUX]["vjepa2"][j]), ("vl_embs", batch[keys.B_VL_EMBS][j])):
            exp = to_torch(np.ascontiguousarray(want[name][row]), dtype)
            assert got.dtype == exp.dtype and torch.equal(got.view(torch.uint8), exp.view(torch.uint8))
    loader.close()


def test_extract_with_storage_matches_the_plain_store(tmp_path):
    """extract --storage on the tiny encoders: the quantized store's dequantized features equal
    the plain store's within the bound, its fingerprint differs, --dry-run shows the bytes."""
    from _extract_fixtures import make_dataset

    from pvi_pipeline.cache.extraction import ExtractJob
    from pvi_pipeline.stages.extract import _storage_option, run

    ds = make_dataset(tmp_path / "ds", episodes=2, length=6)
    base = dict(datasets=[str(ds)], encoders=["vjepa2-tiny"], vlm="vlm-tiny", frames=2, anchor_stride=2)
    assert ExtractJob(out="x", **base).key() == ExtractJob(out="x", storage="", **base).key()
    storage = _storage_option("int8,vjepa2=int4")
    assert storage == "int8,vjepa2=int4-g32" and _storage_option("native") == ""
    plan_text, _ = run(ExtractJob(out=str(tmp_path / "q.zarr"), storage=storage, **base), dry_run=True)
    assert "vjepa2.scale" in plan_text and "vl_embs.scale" in plan_text
    for out, st in (("p.zarr", ""), ("q.zarr", storage)):
        text, failed = run(ExtractJob(out=str(tmp_path / out), storage=st, **base), progress=False)
        assert failed == 0, text
    p, q = CacheStore.open(tmp_path / "p.zarr"), CacheStore.open(tmp_path / "q.zarr")
    assert p.fingerprint != q.fingerprint
    assert (
        q.layout.features["vjepa2"].storage == "int4-g32" and q.layout.features["vl_embs"].storage == "int8"
    )
    for unit in [u.id for u in p.units()]:
        pa, qa = p.read_unit(unit, ["vjepa2", "vl_embs"]), q.read_unit(unit, None)
        for name in ("vjepa2", "vl_embs"):
            spec = q.layout.features[name]
            x = qz.to_float32(pa[name], p.layout.features[name].logical_dtype)
            scales = qa[qz.scale_name(name)]
            back = qz.dequantize(torch.from_numpy(qa[name]), torch.from_numpy(scales), spec.storage).numpy()
            assert (np.abs(back - x) <= qz.error_bound(x, scales, spec.storage) * (1 + 1e-5) + 1e-30).all()
    # a re-run of the same command on the quantized store is a no-op (same fingerprint)
    text, _ = run(ExtractJob(out=str(tmp_path / "q.zarr"), storage=storage, **base), progress=False)
    assert "already committed" in text
