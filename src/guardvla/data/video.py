"""Video files of LeRobot data sets: decode the frames at given timestamps, and encode frames into an mp4.

Decoding goes through PyAV (``pip install 'guardvla[lerobot]'``), which reads every codec LeRobot writes (AV1 by
default, H.264, HEVC). A frame is looked up by its timestamp: the decoded frame whose presentation time is nearest,
and it must lie within half a frame period, or the import stops and names the file and time (a data set whose
video and parquet disagree would otherwise train on the wrong images).
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path
from typing import Sequence

import numpy as np

from guardvla.config import GuardVLAError
from guardvla.io import atomic_save


def _av():
    try:
        import av
    except ImportError:
        raise GuardVLAError("video-encoded LeRobot data need PyAV: pip install 'guardvla[lerobot]'") from None
    return av


def decode_all(path: Path, start: float | None = None, stop: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(presentation times in seconds (N,), frames uint8 (N, H, W, 3)) of the first video stream of ``path``;
    with ``start``/``stop`` only the frames in that window (seconds), reached by seeking to the key frame before
    it (a v3.0 file holds many episodes: decoding one episode's frames never holds the whole file)."""
    av = _av()
    if not Path(path).is_file():
        raise GuardVLAError(f"video file {path} is missing")
    times, frames = [], []
    try:
        with av.open(str(path)) as box:
            stream = box.streams.video[0]
            if start is not None and start > 0 and stream.time_base:
                box.seek(int(start / stream.time_base), stream=stream, backward=True, any_frame=False)
            for frame in box.decode(stream):
                t = float(frame.pts * stream.time_base) if frame.pts is not None else float(frame.time)
                if start is not None and t < start:
                    continue
                if stop is not None and t > stop:
                    break
                times.append(t)
                frames.append(frame.to_ndarray(format="rgb24"))
    except av.FFmpegError as e:
        raise GuardVLAError(f"cannot decode video {path}: {e}") from None
    if not frames:
        raise GuardVLAError(f"video {path} holds no frames")
    order = np.argsort(times, kind="stable")
    return np.asarray(times)[order], np.stack(frames)[order]


def frames_at(times: np.ndarray, frames: np.ndarray, wanted: Sequence[float], fps: float, where: str) -> np.ndarray:
    """The frames nearest each of the timestamps ``wanted`` (seconds), each within half a period of 1/``fps``."""
    wanted = np.asarray(wanted, dtype=np.float64)
    idx = np.clip(np.searchsorted(times, wanted), 1, len(times) - 1) if len(times) > 1 else np.zeros(len(wanted), int)
    if len(times) > 1:
        idx = np.where(np.abs(times[idx - 1] - wanted) <= np.abs(times[idx] - wanted), idx - 1, idx)
    gap = np.abs(times[idx] - wanted)
    if gap.size and gap.max() > 0.5 / fps + 1e-6:
        t = float(wanted[int(gap.argmax())])
        raise GuardVLAError(f"{where}: no frame at t={t:.3f} s (the nearest is {gap.max():.3f} s away, at {fps:g} fps)")
    return frames[idx]


def encode(path: Path, frames: np.ndarray, fps: int, codec: str = "libsvtav1") -> None:
    """Write ``frames`` (T, H, W, 3) uint8 as an mp4 of ``codec`` (LeRobot's default AV1, or ``libx264``)
    atomically; frame t is shown at t / fps."""
    av = _av()
    frames = np.asarray(frames, dtype=np.uint8)
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise GuardVLAError(f"frames to encode must be (T, H, W, 3), got {list(frames.shape)}")

    def write(tmp: Path) -> None:
        with av.open(str(tmp), mode="w", format="mp4") as box:
            stream = box.add_stream(codec, rate=Fraction(fps))
            stream.width, stream.height = frames.shape[2], frames.shape[1]
            stream.pix_fmt = "yuv420p"
            stream.time_base = Fraction(1, fps)
            stream.options = {"crf": "18"} if codec == "libx264" else {}
            for t, a in enumerate(frames):
                f = av.VideoFrame.from_ndarray(a, format="rgb24")
                f.pts = t
                for packet in stream.encode(f):
                    box.mux(packet)
            for packet in stream.encode():
                box.mux(packet)

    atomic_save(Path(path), write, suffix=".mp4")
