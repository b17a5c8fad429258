"""MP4 encode/decode with PyAV: one video stream per camera, frame i at exactly i / fps.

Encoding puts every frame on an exact grid (stream time base 1/fps, pts = i), which is what
LeRobot's timestamp lookups need (reference `lerobot_format.md` §4.1). Decoding is sequential:
a whole file, or the `[from_s, to_s)` range of a v3.0 file holding several episodes, in one pass.

`DECODE_COUNTS` counts decoded frames per file so tests (and benchmarks) can check that a work
unit decodes each frame once.
"""

from __future__ import annotations

import collections
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

# path (str) -> number of frames decoded from it in this process. Reset with `.clear()`.
DECODE_COUNTS: collections.Counter[str] = collections.Counter()


class VideoError(ValueError):
    """A video file that cannot be written or read as expected (the message names the file)."""

    def __init__(self, path: str | Path, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{path}: {reason}")

    def __reduce__(self):
        return (type(self), (self.path, self.reason))


@dataclass(frozen=True)
class VideoSpec:
    """Encoder settings. h264 (libx264) by default: every decoder reads it (torchcodec, PyAV,
    and decord, which GR00T N1.5's legacy loader uses and which cannot read AV1). crf 18 is
    near-lossless for rendered scenes; gop 2 keeps random access cheap as LeRobot's AV1 g=2 does.
    """

    codec: str = "libx264"
    pix_fmt: str = "yuv420p"
    crf: int = 18
    gop: int = 2
    preset: str = "veryfast"
    options: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)

    def codec_name(self) -> str:
        """The codec name as a decoder reports it (`video.codec` in LeRobot's info.json)."""
        return _CODEC_NAMES.get(self.codec, self.codec)


_CODEC_NAMES = {"libx264": "h264", "libsvtav1": "av1", "libaom-av1": "av1", "libx265": "hevc"}


def _encoder_options(spec: VideoSpec) -> dict[str, str]:
    opts: dict[str, str] = {}
    if spec.codec in ("libx264", "libx265"):
        # bframes=0: pts order == decode order, so the stream never needs reordering delay.
        opts = {"crf": str(spec.crf), "preset": spec.preset, "bf": "0"}
    elif spec.codec == "libsvtav1":
        opts = {"crf": str(spec.crf), "preset": "12"}
    opts.update(spec.options)
    return opts


def write_video(path: str | Path, frames: np.ndarray, fps: float, spec: VideoSpec | None = None) -> Path:
    """Encode uint8 frames [T, H, W, 3] into an mp4 at `fps`; frame i gets timestamp i / fps.

    H and W must be even (yuv420p). The file is written to `path` directly; callers that need an
    atomic commit write to a temporary name and rename.
    """
    spec = spec or VideoSpec()
    path = Path(path)
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise VideoError(path, f"expected uint8 frames [T, H, W, 3], got {frames.dtype} {frames.shape}")
    num, height, width, _ = frames.shape
    if num == 0:
        raise VideoError(path, "no frames to encode")
    if height % 2 or width % 2:
        raise VideoError(path, f"{spec.pix_fmt} needs even height and width, got {height}x{width}")
    rate = Fraction(fps).limit_denominator(1001)
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w", format="mp4") as container:
        stream = container.add_stream(spec.codec, rate=rate, options=_encoder_options(spec))
        stream.width, stream.height, stream.pix_fmt = width, height, spec.pix_fmt
        stream.codec_context.gop_size = spec.gop
        stream.codec_context.time_base = 1 / rate
        for i in range(num):
            frame = av.VideoFrame.from_ndarray(frames[i], format="rgb24")
            frame.pts = i
            frame.time_base = 1 / rate
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    return path


@dataclass
class DecodedVideo:
    """frames uint8 [T, H, W, 3]; timestamps float64 [T] in seconds from the start of the file."""

    frames: np.ndarray
    timestamps: np.ndarray


def read_video(
    path: str | Path, from_s: float | None = None, to_s: float | None = None, tolerance_s: float = 1e-4
) -> DecodedVideo:
    """Decode every frame of `path` whose timestamp lies in [from_s, to_s) in one sequential pass.

    With no range, decodes the whole file. For a range, seeks once to the keyframe before
    `from_s` and decodes forward. Raises `VideoError` for missing, unreadable or corrupt files.
    """
    path = Path(path)
    if not path.is_file():
        raise VideoError(path, "video file not found")
    frames: list[np.ndarray] = []
    stamps: list[float] = []
    lo = -np.inf if from_s is None else from_s - tolerance_s
    hi = np.inf if to_s is None else to_s - tolerance_s
    try:
        with av.open(str(path), mode="r") as container:
            if not container.streams.video:
                raise VideoError(path, "no video stream")
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            if from_s:
                container.seek(int(from_s / stream.time_base), stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                DECODE_COUNTS[str(path)] += 1
                ts = float(frame.pts * stream.time_base)
                if ts < lo:
                    continue
                if ts >= hi:
                    break
                frames.append(frame.to_ndarray(format="rgb24"))
                stamps.append(ts)
    except av.error.FFmpegError as err:
        raise VideoError(path, f"cannot decode ({type(err).__name__}: {err.strerror})") from err
    if not frames:
        raise VideoError(path, f"no frames in [{from_s}, {to_s})")
    return DecodedVideo(np.stack(frames), np.asarray(stamps, dtype=np.float64))


def probe_video(path: str | Path) -> dict:
    """Codec, pixel format, size and frame rate of the first video stream (LeRobot `info` block)."""
    with av.open(str(path), mode="r") as container:
        stream = container.streams.video[0]
        ctx = stream.codec_context
        return {
            "codec": ctx.name,
            "pix_fmt": ctx.pix_fmt,
            "height": ctx.height,
            "width": ctx.width,
            "fps": float(stream.average_rate) if stream.average_rate else None,
            "frames": stream.frames,
        }
