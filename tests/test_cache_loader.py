"""CacheLoader: exact resume, rank sharding, mixture weights, bf16 round trip, clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pvi_pipeline.cache.loader import CacheLoader
from pvi_pipeline.cache.synthetic import make_synthetic_store, synthetic_arrays
from pvi_pipeline.errors import UserError
from pvi_pipeline.schemas import keys


@pytest.fixture(scope="module")
def caches(tmp_path_factory):
    root = tmp_path_factory.mktemp("caches")
    a = make_synthetic_store(root / "a.zarr", num_episodes=4, seed=1, lengths=[6, 7, 8, 9])
    b = make_synthetic_store(root / "b.zarr", num_episodes=2, seed=2, lengths=[10, 12], identity="other")
    return a, b


def _ids(batch):
    return list(zip(batch[keys.B_EPISODE_INDEX].tolist(), batch[keys.B_FRAME_INDEX].tolist(), strict=True))


def test_exact_resume_matches_uninterrupted(caches):
    a, b = caches
    ref = CacheLoader([a.path, b.path], batch_size=4, seed=3)
    full = [next(ref) for _ in range(12)]
    first = CacheLoader([a.path, b.path], batch_size=4, seed=3)
    for _ in range(5):
        next(first)
    state = first.state_dict()
    resumed = CacheLoader([a.path, b.path], batch_size=4, seed=3)
    resumed.load_state_dict(state)
    for want in full[5:]:
        got = next(resumed)
        assert _ids(got) == _ids(want)
        assert torch.equal(
            got[keys.B_AUX]["vjepa2"].view(torch.int16), want[keys.B_AUX]["vjepa2"].view(torch.int16)
        )
        assert torch.equal(got[keys.B_ACTION], want[keys.B_ACTION])
    other_seed = CacheLoader([a.path, b.path], batch_size=4, seed=4)
    assert [_ids(next(other_seed)) for _ in range(3)] != [_ids(x) for x in full[:3]]


def test_one_epoch_is_a_permutation_and_ranks_are_disjoint(caches):
    a, _ = caches
    n = a.manifest().num_rows  # 30
    world, bs = 3, 2
    per_rank = []
    for rank in range(world):
        loader = CacheLoader(a.path, batch_size=bs, seed=0, rank=rank, world_size=world)
        per_rank.append([s for _ in range(n // (world * bs)) for s in _ids(next(loader))])
    seen = [s for r in per_rank for s in r]
    assert len(seen) == n and len(set(seen)) == n  # disjoint, and together one full epoch
    for r in range(world):
        for q in range(r + 1, world):
            assert not set(per_rank[r]) & set(per_rank[q])


def test_mixture_weights(caches):
    a, b = caches
    loader = CacheLoader([a.path, b.path], aux=[], with_vlm=False, batch_size=50, seed=0, weights=[0.8, 0.2])
    picks = [c for k in range(40) for c, _ in loader.samples(k)]
    share = np.mean(np.asarray(picks) == 0)
    assert abs(share - 0.8) < 0.03
    only_b = CacheLoader([a.path, b.path], aux=[], batch_size=8, seed=0, weights=[0.0, 1.0])
    assert {c for c, _ in only_b.samples(0)} == {1}


def test_bf16_round_trip_and_normalization(caches):
    a, _ = caches
    loader = CacheLoader(a.path, batch_size=6, seed=0)
    batch = next(loader)
    units = {u.episode_index: u for u in a.units()}
    for j, (ep, frame) in enumerate(_ids(batch)):
        stored = synthetic_arrays(a.layout, units[ep], seed=1)
        got = batch[keys.B_AUX]["vjepa2"][j]
        assert got.dtype == torch.bfloat16
        assert np.array_equal(got.view(torch.int16).numpy().view(np.uint16), stored["vjepa2"][frame])
        raw = stored["state"][frame]  # stats min -2 / max 2 -> x / 2
        np.testing.assert_allclose(batch[keys.B_STATE][j].numpy(), raw / 2, atol=1e-6)
        assert batch[keys.B_VL_EMBS].dtype == torch.float32


def test_zero_copy_bf16_view():
    from pvi_pipeline.cache.loader import to_torch

    bits = np.array([0x3F80, 0x4000, 0x7F7F], dtype=np.uint16)  # 1.0, 2.0, max bf16 (> fp16 max)
    t = to_torch(bits, "bfloat16")
    assert t.tolist()[:2] == [1.0, 2.0] and t[2].item() > 65504
    assert t.data_ptr() == bits.ctypes.data


def test_clear_errors(caches, tmp_path):
    a, _ = caches
    with pytest.raises(UserError, match="no encoder feature.*dinov2"):
        CacheLoader(a.path, aux=["dinov2"])
    from pvi_pipeline.cache.store import CacheStore
    from pvi_pipeline.cache.synthetic import synthetic_layout, synthetic_units

    empty = CacheStore.create(
        tmp_path / "empty.zarr", synthetic_layout(), {"state": {}, "action": {}}, synthetic_units(2)
    )
    with pytest.raises(UserError, match="no committed samples"):
        CacheLoader(empty.path)


def test_data_wait_is_measured(caches):
    a, _ = caches
    loader = CacheLoader(a.path, batch_size=4, seed=0)
    for _ in range(3):
        next(loader)
    assert loader.data_wait_s > 0


def test_focus_oversamples_a_frame_range_exactly_and_resumes(caches):
    """--focus-frames: one epoch draws each focused sample `repeat` times and every other sample
    once; the order stays a pure function of the position, so a resume sees the same batches."""
    a, _ = caches  # 4 episodes of 6..9 frames: frames 2..3 exist in each
    n = a.manifest().num_rows  # 30
    loader = CacheLoader(a.path, aux=[], with_vlm=False, batch_size=1, seed=0, focus=(2, 4, 3))
    assert loader.num_samples == n + 2 * 8  # 8 focused samples, each drawn 2 more times
    epoch = [s for k in range(loader.num_samples) for s in _ids(next(loader))]
    counts = {s: epoch.count(s) for s in set(epoch)}
    assert len(counts) == n
    assert all(c == (3 if frame in (2, 3) else 1) for (_, frame), c in counts.items())

    plain = CacheLoader(a.path, aux=[], with_vlm=False, batch_size=4, seed=0)
    first = CacheLoader(a.path, aux=[], with_vlm=False, batch_size=4, seed=0, focus=(2, 4, 3))
    want = [_ids(next(first)) for _ in range(8)]
    assert want != [_ids(next(plain)) for _ in range(8)]
    resumed = CacheLoader(a.path, aux=[], with_vlm=False, batch_size=4, seed=0, focus=(2, 4, 3))
    resumed.load_state_dict(
        CacheLoader(a.path, aux=[], with_vlm=False, batch_size=4, seed=0, focus=(2, 4, 3)).state_dict()
        | {"next_batch": 3}
    )
    assert [_ids(next(resumed)) for _ in range(5)] == want[3:]
    with pytest.raises(UserError, match="focus"):
        plain.load_state_dict(first.state_dict())  # another sampling: not a resume of this run
    with pytest.raises(UserError, match=r"no sample is anchored at frames \[50, 60\)"):
        CacheLoader(a.path, aux=[], with_vlm=False, focus=(50, 60, 2))


def test_read_batch_of_chosen_samples_equals_the_stream_batch(caches):
    a, b = caches
    loader = CacheLoader([a.path, b.path], batch_size=4, seed=5)
    picks = loader.samples(2)
    want = [next(loader) for _ in range(3)][2]
    got = loader.read_batch(picks)
    assert _ids(got) == _ids(want)
    assert torch.equal(got[keys.B_VL_EMBS].float(), want[keys.B_VL_EMBS].float())
    assert torch.equal(got[keys.B_STATE], want[keys.B_STATE])
