"""Camera frames in mp4 files with PyAV: LeRobot's videos (many episodes back to back in one file in v3.0, one per
episode in v2.x), encoded and decoded without LeRobot, torchvision or torchcodec."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np

from mpdiff.data.formats.base import need
from mpdiff.errors import InputError

CODEC = "libx264"  # H.264 in the PyAV wheel; LeRobot decodes it as well as its default AV1, and encodes it faster
CRF = 18  # x264's "visually lossless" end of its scale: uint8 frames come back within a few grey levels
GOP = 2  # a key frame every 2 frames, as LeRobot encodes: its training reads random frames, so seeks stay short
PIX_FMT = "yuv420p"  # LeRobot's (and every player's) pixel format; it needs even heights and widths


class VideoWriter:
    """Frames of many episodes appended to one mp4 at `fps`; `append` returns the episode's first timestamp, s.

    Written under a temporary name: `close()` renames it into place, `abort()` removes it."""

    def __init__(self, path: Path, fps: int, height: int, width: int) -> None:
        av = need("av", "mp4 video")
        if height % 2 or width % 2:
            raise InputError(f"{path}: frames of {height} x {width}; {PIX_FMT} video needs even sizes")
        self.path, self.fps, self.count = path, fps, 0
        self.tmp = path.with_name(f".{path.name}.tmp")
        self.tmp.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(self.tmp), "w", format="mp4")
        self.stream = self.container.add_stream(CODEC, rate=fps, options={"crf": str(CRF), "g": str(GOP)})
        self.stream.height, self.stream.width, self.stream.pix_fmt = height, width, PIX_FMT
        self._frame = av.VideoFrame

    def append(self, frames: np.ndarray) -> float:
        """Encode (T, H, W, 3) uint8 frames after those already written; returns their start time, s."""
        start = self.count / self.fps
        for frame in frames:
            video_frame = self._frame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            video_frame.pts, video_frame.time_base = self.count, Fraction(1, self.fps)
            for packet in self.stream.encode(video_frame):
                self.container.mux(packet)
            self.count += 1
        return start

    def size_mb(self) -> float:
        return self.tmp.stat().st_size / 2**20

    def close(self) -> None:
        for packet in self.stream.encode():  # flush the encoder's delayed frames
            self.container.mux(packet)
        self.container.close()
        self.tmp.replace(self.path)

    def abort(self) -> None:
        self.container.close()
        self.tmp.unlink(missing_ok=True)


def probe(path: Path) -> tuple[int, int, str, float]:
    """(height, width, codec name, duration s) of the first video stream. Raises InputError when the file is missing,
    truncated or holds no video (an mp4 whose index sits at its end cannot be opened once cut)."""
    av = need("av", "mp4 video")
    if not path.is_file():
        raise InputError(f"{path}: missing video file")
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise InputError(f"{path}: no video stream")
            stream = container.streams.video[0]
            duration = float(stream.duration * stream.time_base) if stream.duration else 0.0
            return stream.height, stream.width, stream.codec_context.name, duration
    except av.FFmpegError as e:
        raise InputError(f"{path}: cannot open the video (truncated or corrupt?): {e}") from e


def decode(path: Path, times: np.ndarray, fps: float) -> np.ndarray:
    """The frames shown at `times` (T,) s in `path`, as (T, H, W, 3) uint8 RGB.

    Seeks to the key frame before times[0] and decodes forwards; each time takes the frame whose timestamp is
    nearest, within a quarter of a frame period (LeRobot's v3.0 timestamps are exact multiples of 1 / fps)."""
    av = need("av", "mp4 video")
    tolerance = 0.25 / fps
    found: list[tuple[float, np.ndarray]] = []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            if times[0] > tolerance:
                container.seek(int((times[0] - tolerance) / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                t = float(frame.pts * stream.time_base) if frame.pts is not None else frame.time
                if t < times[0] - tolerance:
                    continue
                if t > times[-1] + tolerance:
                    break
                found.append((t, frame.to_ndarray(format="rgb24")))
    except (av.FFmpegError, IndexError) as e:
        raise InputError(f"{path}: cannot decode the video (truncated or corrupt?): {e}") from e
    if not found:
        raise InputError(f"{path}: no frames between {times[0]:.3f} s and {times[-1]:.3f} s")
    stamps = np.array([t for t, _ in found])
    nearest = np.abs(stamps[None, :] - times[:, None]).argmin(1)  # (T,) index into the decoded frames
    gap = np.abs(stamps[nearest] - times)
    if gap.max() > tolerance:
        k = int(gap.argmax())
        raise InputError(f"{path}: no frame at {times[k]:.4f} s (the nearest is {stamps[nearest[k]]:.4f} s)")
    return np.stack([found[i][1] for i in nearest])
