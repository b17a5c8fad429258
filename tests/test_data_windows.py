"""Frame windows at episode edges and on history prefixes; action chunks with padding."""

import numpy as np
import pytest
from pydantic import ValidationError

from pvi_pipeline.data.windows import WindowSpec, action_chunk, window_frame_indices


def _ts(n, fps):
    return (np.arange(n) / fps).astype(np.float32)


def test_start_of_episode_repeats_first_frame():
    spec = WindowSpec(num_frames=8, sample_fps=4.0)
    ts = _ts(300, 50)
    np.testing.assert_array_equal(window_frame_indices(ts, 0, spec), np.zeros(8, int))
    # t=30 (0.6 s): targets 0.6 - k/4 -> only k = 0, 1, 2 lie inside the episode.
    idx = window_frame_indices(ts, 30, spec)
    np.testing.assert_array_equal(idx, [0, 0, 0, 0, 0, 5, 18, 30])


def test_ties_go_to_later_frame_and_spacing_at_50fps():
    # 0.25 s at 50 fps is 12.5 frames: every other target is a tie, resolved to the later frame.
    spec = WindowSpec(num_frames=8, sample_fps=4.0)
    idx = window_frame_indices(_ts(300, 50), 200, spec)
    np.testing.assert_array_equal(idx, [113, 125, 138, 150, 163, 175, 188, 200])


def test_history_prefix_gives_same_indices_as_full_episode():
    spec = WindowSpec(num_frames=4, sample_fps=4.0)
    full = _ts(120, 50)
    for t in range(120):
        prefix = (np.arange(t + 1) / 50).astype(np.float32)  # what online eval has seen so far
        got = window_frame_indices(prefix, t, spec)
        np.testing.assert_array_equal(got, window_frame_indices(full, t, spec))
        assert got[-1] == t and (np.diff(got) >= 0).all() and got.min() >= 0


def test_sample_rate_above_dataset_rate_repeats_frames():
    idx = window_frame_indices(_ts(10, 2), 5, WindowSpec(num_frames=4, sample_fps=4.0))
    np.testing.assert_array_equal(idx, [4, 4, 5, 5])  # 2.25 s->5 (tie, later), 2.0->4, 2.5->5 ...


def test_anchor_out_of_range():
    with pytest.raises(IndexError):
        window_frame_indices(_ts(5, 50), 5, WindowSpec())


def test_action_chunk_pads_with_last_action_and_masks():
    action = np.arange(20 * 2, dtype=np.float32).reshape(20, 2)
    chunk, mask = action_chunk(action, 0, 16)
    np.testing.assert_array_equal(chunk, action[:16])
    assert mask.all()
    chunk, mask = action_chunk(action, 15, 16)
    np.testing.assert_array_equal(chunk[:5], action[15:])
    np.testing.assert_array_equal(chunk[5:], np.repeat(action[-1:], 11, 0))
    np.testing.assert_array_equal(mask, [True] * 5 + [False] * 11)
    chunk, mask = action_chunk(action, 19, 16)
    assert mask.sum() == 1 and chunk.dtype == np.float32 and chunk.shape == (16, 2)


def test_window_spec_round_trip_and_validation():
    spec = WindowSpec(num_frames=2, sample_fps=8.0, action_horizon=4)
    assert WindowSpec.from_dict(spec.to_dict()) == spec
    assert WindowSpec().to_dict() == {"num_frames": 8, "sample_fps": 4.0, "action_horizon": 16}
    with pytest.raises(ValidationError, match="num_frames"):
        WindowSpec(num_frames=0)
    with pytest.raises(ValidationError, match="sample_fps"):
        WindowSpec(sample_fps=-1)
