"""Parity: features the eval path computes online equal the cached ones, bitwise on CPU.

The cache was computed by `extract` from frames decoded from the dataset's mp4s, so the eval path
is fed the decoded frames of the same recorded episode, one env step at a time, through the same
`FrameHistory` -> `window_frame_indices` -> encoders/VLM code a rollout uses."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import eval_pipeline_helpers as helpers  # noqa: E402

from pvi_pipeline.evaluation.runtime import (  # noqa: E402
    FrameHistory,
    _load_encoder_from_spec,
    _load_vlm_from_spec,
    online_features,
)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("parity")
    dataset = helpers.make_dataset(root, steps=40)
    encoders = ("vjepa2-tiny", "dinov2-tiny")
    # batch_size=1: extract's forward then has the eval's batch of one, so CPU kernels (whose
    # blocking depends on the batch size) do the same arithmetic and the bits can match.
    bitwise = helpers.make_cache(dataset, root, anchor_stride=3, encoders=encoders, batch_size=1, name="b1")
    batched = helpers.make_cache(dataset, root, anchor_stride=3, encoders=encoders, batch_size=16, name="b16")
    return dataset, {"b1": bitwise, "b16": batched}


@pytest.mark.parametrize("cache_name", ["b1", "b16"])
def test_online_features_equal_cached_features(recorded, cache_name):
    from pvi_pipeline.cache import CacheStore
    from pvi_pipeline.data.lerobot import load_episode
    from pvi_pipeline.data.windows import WindowSpec
    from pvi_pipeline.schemas.keys import VIEWS

    dataset, caches = recorded
    cache_path = caches[cache_name]
    store = CacheStore.open(cache_path)
    encoders = [_load_encoder_from_spec(store.encoders[name], "cpu") for name in ("vjepa2", "dinov2")]
    vlm = _load_vlm_from_spec(store.vlm, "cpu")
    for loaded in [*encoders, vlm]:  # the store recorded the identities of these very weights
        recorded = store.vlm if loaded is vlm else store.encoders[loaded.spec.name]
        assert len(recorded["identity"]) == 64 and recorded["identity"] == loaded.spec.identity
    window = WindowSpec.from_dict(store.window)
    manifest = store.manifest().to_pylist()
    unit = manifest[0]["unit"]
    cached = store.read_unit(unit)
    anchors = {int(f): i for i, f in enumerate(cached["frame_index"])}
    assert len(anchors) >= 10 and min(anchors) == 0

    episode = load_episode(dataset, manifest[0]["episode_index"])  # frames decoded from the mp4s
    history = FrameHistory(fps=episode.fps, lookback_s=(window.num_frames - 1) / window.sample_fps)
    compared = 0
    for t in range(len(episode)):
        assert history.append({v: episode.frames[v][t] for v in VIEWS}) == t
        if t not in anchors:
            continue
        online = online_features(history, t, encoders, vlm, window, episode.task)
        row = anchors[t]
        for name in ("vjepa2", "dinov2", "vl_embs"):
            got = online[name][0].numpy()
            want = cached[name][row]
            assert got.dtype == want.dtype == np.float32
            if cache_name == "b1":
                assert np.array_equal(got, want), (
                    f"{name} differs at anchor {t}: max |d| {np.abs(got - want).max()}"
                )
            else:  # extract's default batch of 16: same values up to float32 rounding of the kernels
                np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5, err_msg=f"{name} at anchor {t}")
        assert np.array_equal(online["vl_mask"][0].numpy(), cached["vl_mask"][row])
        compared += 1
    assert compared == len(anchors)
    # The history timestamps are the dataset's (t / fps as float32), so windows index the same frames.
    assert np.array_equal(
        np.asarray(history.timestamps, dtype=np.float32), episode.timestamp.astype(np.float32)
    )
    # Only the frames a window can still reach are kept.
    assert len(history.frames) <= int(np.ceil(history.lookback_s * episode.fps)) + 3


def test_frame_history_gives_the_extract_window():
    from pvi_pipeline.data.windows import WindowSpec, window_frame_indices

    spec = WindowSpec(num_frames=4, sample_fps=4.0)
    history = FrameHistory(fps=50.0, lookback_s=3 / 4.0)
    for t in range(60):
        history.append(
            {"cam_high": np.full((2, 2, 3), t, np.uint8), "cam_left_wrist": np.zeros((2, 2, 3), np.uint8)}
        )
    full_ts = np.arange(60, dtype=np.float64) / 50.0
    idx = window_frame_indices(full_ts.astype(np.float32), 59, spec)
    assert list(idx) == [22, 34, 47, 59] or list(idx) == list(window_frame_indices(full_ts, 59, spec))
    clip = history.clip(idx)  # [V, T, H, W, 3]
    assert clip.shape == (2, 4, 2, 2, 3) and list(clip[0, :, 0, 0, 0]) == list(idx)
    assert history.views == ["cam_high", "cam_left_wrist"]


def test_eval_refuses_encoder_weights_other_than_the_recorded(tmp_path, recorded):
    """A recorded spec whose weights have changed on disk since: loading it for eval fails,
    naming the encoder, both identities and where each came from."""
    import shutil

    from safetensors.torch import load_file, save_file

    from pvi_pipeline.cache import CacheStore
    from pvi_pipeline.encoders import checkpoint_spec
    from pvi_pipeline.encoders.presets import tiny_preset_dir
    from pvi_pipeline.errors import UserError

    folder = tmp_path / "dino"
    shutil.copytree(tiny_preset_dir("dinov2-tiny"), folder)
    spec = checkpoint_spec(str(folder)).to_dict()
    assert _load_encoder_from_spec(spec, "cpu", "run R").spec.identity == spec["identity"]  # same: fine
    weights = folder / "model.safetensors"
    tensors = load_file(weights)
    key = sorted(tensors)[-1]
    tensors[key] = tensors[key] + 1.0
    save_file(tensors, weights, metadata={"format": "pt"})
    with pytest.raises(UserError) as err:
        _load_encoder_from_spec(spec, "cpu", "run R (R/config.json)")
    message = str(err.value)
    assert "encoder dinov2" in message and spec["identity"] in message and str(folder.resolve()) in message
    assert "run R (R/config.json)" in message
    new_identity = checkpoint_spec(str(folder)).identity
    assert new_identity != spec["identity"] and new_identity in message

    # The VLM of a cache with a recorded identity other than its preset's weights.
    vlm_spec = dict(CacheStore.open(recorded[1]["b1"]).vlm, identity="0" * 64)
    with pytest.raises(UserError, match="encoder vlm: .* but the cache records 0000"):
        _load_vlm_from_spec(vlm_spec, "cpu")
    # A recorded spec that names no weights at all (no preset, no folder) is a clear error too.
    with pytest.raises(UserError, match="no preset name and no checkpoint folder"):
        _load_encoder_from_spec({k: v for k, v in spec.items() if k != "checkpoint"}, "cpu", "cache C")
