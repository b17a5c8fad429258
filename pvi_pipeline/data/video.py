"""MP4 encode/decode with PyAV: one video stream per camera, frame i at exactly i / fps.

Encoding puts every frame on an exact grid (stream time base 1/fps, pts = i), which is what
LeRobot's timestamp lookups need (docs/reference/lerobot_format.md §4.1). `concat_videos` packs
episodes into one v3.0 file by stream copy (packets remuxed with a frame offset, nothing
re-encoded), so frames decode bit-identically to the per-episode encode. Decoding is sequential:
a whole file, or the `[from_s, to_s)` range of a v3.0 file holding several episodes, in one pass
that stops demuxing at the end of the range.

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
        # threads=1: the threaded encoder's bytes varied between runs (tests/test_data_packed.py
        # resume-equals-uninterrupted failed on one mp4), and a resumed store must equal a clean one.
        opts = {"crf": str(spec.crf), "preset": spec.preset, "bf": "0", "threads": "1"}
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


def _decode_until(container, stream, hi: float):
    """Frames of `stream` in decode order, without decoding packets whose dts is at or past `hi`
    seconds (pts >= dts, so none of their frames is wanted): in a file packing several episodes
    the next episode's frames are never decoded. The decoder is flushed at the end."""
    for packet in container.demux(stream):
        if packet.dts is not None and packet.size and float(packet.dts * stream.time_base) >= hi:
            break
        yield from packet.decode()  # the final empty packet flushes the decoder
    else:
        return
    yield from stream.codec_context.decode(None)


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
                target = round(from_s / stream.time_base)  # round: k / fps must not fall a tick short
                container.seek(target, stream=stream, backward=True, any_frame=False)
            for frame in _decode_until(container, stream, hi):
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
    """Codec, pixel format, size and frame rate of the first video stream (LeRobot `info` block).
    Raises `VideoError` for a missing or unreadable file."""
    try:
        with av.open(str(path), mode="r") as container:
            if not container.streams.video:
                raise VideoError(path, "no video stream")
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
    except av.error.FFmpegError as err:
        raise VideoError(path, f"cannot open ({type(err).__name__}: {err.strerror})") from err


def _stream_params(stream) -> tuple:
    """What stream copy needs equal between files: codec, size, pixel format, extradata."""
    c = stream.codec_context
    return (c.name, c.width, c.height, c.pix_fmt, bytes(c.extradata or b""))


def concat_videos(path: str | Path, sources: list[tuple[str | Path, int | None]], fps: float) -> list[int]:
    """Write `path` (an mp4) holding the frames of every source one after the other, by stream
    copy: each source's packets are remuxed with their pts/dts shifted by the frames before them
    (frame i of the result at exactly i / fps); nothing is re-encoded.

    sources: (mp4 path, frames to keep or None for all); keeping the first k frames of a packed
    file truncates it back to its first episodes. Every source must have the same codec, size,
    pixel format and codec extradata (the same encoder settings) and frames on the 1/fps grid.
    The output is byte-for-byte a function of the packets, so truncating a packed file gives the
    file as it was. Returns the number of frames taken from each source. `path` is written
    directly: callers that need an atomic commit write a temporary name and rename.
    """
    path = Path(path)
    rate = Fraction(fps).limit_denominator(1001)
    tb = 1 / rate
    inputs = []
    try:
        for src, _ in sources:
            if not Path(src).is_file():
                raise VideoError(src, "video file not found")
            inputs.append(av.open(str(src), mode="r"))
        streams = []
        for (src, _), container in zip(sources, inputs, strict=True):
            if not container.streams.video:
                raise VideoError(src, "no video stream")
            streams.append(container.streams.video[0])
        for (src, _), stream in zip(sources, streams, strict=True):
            if _stream_params(stream) != _stream_params(streams[0]):
                raise VideoError(
                    src, f"cannot be concatenated by stream copy with {sources[0][0]} (other codec settings)"
                )
        taken: list[int] = []
        path.parent.mkdir(parents=True, exist_ok=True)
        with av.open(str(path), mode="w", format="mp4") as out:
            ostream = out.add_stream_from_template(streams[0], opaque=True)  # no encoder lookup (AV1: dav1d)
            ostream.time_base = tb
            # The template carries the source's probed bit rate into the mp4 'btrt' box; 0 lets
            # the muxer derive it from the packets, so the bytes depend on the packets only.
            ostream.codec_context.bit_rate = 0
            offset = 0
            for (src, limit), stream in zip(sources, streams, strict=True):
                frames, last = 0, -1
                for packet in stream.container.demux(stream):
                    if packet.size == 0 or packet.pts is None:
                        continue
                    idx = packet.pts * stream.time_base / tb
                    didx = (packet.dts if packet.dts is not None else packet.pts) * stream.time_base / tb
                    if idx.denominator != 1 or didx.denominator != 1:
                        raise VideoError(
                            src,
                            f"packet at {float(packet.pts * stream.time_base)} s is off the 1/{fps} s grid",
                        )
                    if limit is not None and idx >= limit:
                        continue
                    packet.stream = ostream
                    packet.time_base = tb
                    packet.pts, packet.dts, packet.duration = offset + int(idx), offset + int(didx), 1
                    out.mux(packet)
                    frames, last = frames + 1, max(last, int(idx))
                if last + 1 != frames:
                    raise VideoError(src, f"frames are not numbered 0..{frames - 1} on the 1/{fps} s grid")
                if limit is not None and frames != limit:
                    raise VideoError(src, f"has {frames} frames, fewer than the {limit} to keep")
                taken.append(frames)
                offset += frames
    except av.error.FFmpegError as err:
        raise VideoError(path, f"cannot remux ({type(err).__name__}: {err.strerror})") from err
    finally:
        for container in inputs:
            container.close()
    return taken
