"""PyAV video encode/decode: exact timestamps, codec tolerance, range decode, decode counting."""

import numpy as np
import pytest

from pvi_pipeline.data import video
from pvi_pipeline.data.synthetic import smooth_frames
from pvi_pipeline.data.video import VideoError, VideoSpec, probe_video, read_video, write_video

# libx264 crf 18 yuv420p on 32x48 frames: chroma subsampling blurs the square's edges, so the
# bound is on the mean error and PSNR, not the max.
MEAN_ABS_TOL = 6.0
MIN_PSNR_DB = 28.0


def _psnr(a, b):
    mse = ((a.astype(np.float64) - b) ** 2).mean()
    return 10 * np.log10(255**2 / mse)


def test_round_trip_timestamps_exact_and_frames_close(tmp_path):
    frames = smooth_frames(30, 32, 48)
    path = write_video(tmp_path / "v.mp4", frames, fps=50)
    out = read_video(path)
    assert out.frames.shape == frames.shape
    np.testing.assert_array_equal(out.timestamps, np.arange(30) / 50)  # exact i / fps
    assert np.abs(out.frames.astype(int) - frames).mean() < MEAN_ABS_TOL
    assert _psnr(out.frames, frames) > MIN_PSNR_DB
    info = probe_video(path)
    assert (info["codec"], info["pix_fmt"], info["height"], info["width"]) == ("h264", "yuv420p", 32, 48)
    assert info["fps"] == 50


def test_non_integer_fps_grid(tmp_path):
    frames = smooth_frames(12, 16, 16)
    out = read_video(write_video(tmp_path / "v.mp4", frames, fps=15))
    np.testing.assert_allclose(out.timestamps, np.arange(12) / 15, atol=1e-9)


def test_time_range_decode_matches_full_decode(tmp_path):
    # A v3.0 file holding two "episodes": frames 0-19 and 20-39.
    frames = smooth_frames(40, 32, 48)
    path = write_video(tmp_path / "v.mp4", frames, fps=50)
    full = read_video(path)
    part = read_video(path, from_s=20 / 50, to_s=40 / 50)
    np.testing.assert_allclose(part.timestamps, np.arange(20, 40) / 50, atol=1e-9)
    np.testing.assert_array_equal(part.frames, full.frames[20:])
    first = read_video(path, from_s=0.0, to_s=20 / 50)
    assert len(first.frames) == 20


def test_decode_counter_counts_each_frame_once(tmp_path):
    path = write_video(tmp_path / "v.mp4", smooth_frames(25, 16, 16), fps=50)
    video.DECODE_COUNTS.clear()
    read_video(path)
    assert video.DECODE_COUNTS[str(path)] == 25


def test_av1_when_encoder_available(tmp_path):
    import av

    try:
        av.codec.Codec("libsvtav1", "w")
    except Exception:
        pytest.skip("libsvtav1 encoder not in this PyAV build")
    frames = smooth_frames(10, 32, 48)
    out = read_video(write_video(tmp_path / "v.mp4", frames, 50, VideoSpec(codec="libsvtav1", crf=30)))
    assert len(out.frames) == 10
    assert np.abs(out.frames.astype(int) - frames).mean() < 2 * MEAN_ABS_TOL


def test_bad_inputs_name_the_file(tmp_path):
    with pytest.raises(VideoError, match="even"):
        write_video(tmp_path / "odd.mp4", np.zeros((2, 15, 16, 3), np.uint8), 50)
    with pytest.raises(VideoError, match="uint8"):
        write_video(tmp_path / "f.mp4", np.zeros((2, 16, 16, 3), np.float32), 50)
    with pytest.raises(VideoError, match="not found"):
        read_video(tmp_path / "missing.mp4")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video" * 100)
    with pytest.raises(VideoError, match="junk.mp4"):
        read_video(junk)
