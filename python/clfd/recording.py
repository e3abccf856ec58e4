"""A synchronized multi-view recording (:class:`Recording`) and how its frames are read: a video
file (or a time span of one) or a folder of images, each frame centre-cropped to a square and
resized. :mod:`clfd.video` imports recordings of every layout into a demo store, and
:mod:`clfd.lerobot` finds a LeRobotDataset's episodes as recordings."""

from __future__ import annotations

import pathlib
import warnings
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from clfd import DataError, inputs

__all__ = [
    "IMAGE_SUFFIXES",
    "VIDEO_SUFFIXES",
    "Recording",
    "read_view",
    "video_duration",
    "video_fps",
]

VIDEO_SUFFIXES = (".mov", ".mp4", ".avi", ".mkv", ".webm")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass
class Recording:
    """One synchronized recording: a name, its views (video files or frame folders), the
    split it belongs to when the layout says (``None``: drawn at import), and each view's
    ``(start, end)`` seconds in its file when the recording is part of one (LeRobot's files
    hold many episodes)."""

    name: str
    views: list[pathlib.Path]
    split: str | None = None
    spans: list[tuple[float, float]] | None = None


def _square(frame: np.ndarray, side: int) -> np.ndarray:
    """Centre crop to a square, then area-average (or repeat) to ``side`` x ``side``."""
    import torch
    import torch.nn.functional as F

    h, w = frame.shape[:2]
    s = min(h, w)
    top, left = (h - s) // 2, (w - s) // 2
    crop = np.ascontiguousarray(frame[top : top + s, left : left + s, :3])
    if s == side:
        return crop
    x = torch.from_numpy(crop).permute(2, 0, 1)[None].float()
    x = F.interpolate(x, size=(side, side), mode="area" if s > side else "bilinear")
    return x[0].permute(1, 2, 0).round().clamp(0, 255).byte().numpy()


def read_view(
    path: pathlib.Path, side: int, fps: float | None, span: tuple[float, float] | None = None
) -> Iterator[np.ndarray]:
    """The frames of one view (a video file, its ``span`` in seconds, or a folder of images),
    squared to ``side``, one at a time."""
    if path.is_dir():
        files = sorted(f for f in path.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise DataError(f"{path}: no images ({', '.join(IMAGE_SUFFIXES)})")
        return (_read_image(f, side) for f in files)
    inputs.regular_file(path)  # a FIFO would hang av.open
    return _decode_video(path, side, fps, span)


def _read_image(path: pathlib.Path, side: int) -> np.ndarray:
    """One image squared to ``side``; its size is read from the header and bounded before
    anything is decoded (a 445 KB PNG can claim 12000 x 12000 pixels)."""
    from PIL import Image

    inputs.regular_file(path)
    try:
        with warnings.catch_warnings():  # PIL's own bomb warning: ours is the error below
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as image:
                inputs.check_image_size(image.size, path)
                image = np.array(image.convert("RGB"))
    except DataError:
        raise
    except Image.DecompressionBombError as e:
        raise DataError(f"{path}: {e}") from None
    except Exception as e:  # PIL raises its own types per format
        raise DataError(f"{path}: unreadable image ({e})") from None
    return _square(image, side)


def _decode_video(
    path: pathlib.Path, side: int, fps: float | None, span: tuple[float, float] | None = None
) -> Iterator[np.ndarray]:
    import av

    try:
        container = av.open(str(path))
    except Exception as e:  # PyAV raises its own error types per failure
        raise DataError(f"{path}: unreadable video ({e})") from None
    with container:
        if not container.streams.video:
            raise DataError(f"{path}: no video stream")
        stream = container.streams.video[0]
        rate = float(stream.average_rate or 0) or None
        keep_every = max(1.0, rate / fps) if fps and rate else 1.0
        next_keep = 0.0
        # A frame belongs to the span when its time is in [start, end), to half a frame.
        half = 0.5 / rate if rate else 0.0
        start, end = (span[0] - half, span[1] - half) if span else (float("-inf"), float("inf"))
        try:
            if span and span[0] > 0:
                container.seek(int(span[0] / stream.time_base), stream=stream, backward=True)
            frames = (f for f in container.decode(stream) if f.time is None or f.time >= start)
            for k, frame in enumerate(frames):
                if frame.time is not None and frame.time >= end:
                    break
                if k + 1e-9 >= next_keep:
                    next_keep += keep_every
                    yield _square(frame.to_ndarray(format="rgb24"), side)
        except av.error.FFmpegError as e:
            raise DataError(f"{path}: video decoding failed ({e})") from None


def video_fps(path: pathlib.Path) -> float | None:
    """A video file's frame rate from its header (None: a folder of images, or not said)."""
    if path.is_dir():
        return None
    import av

    try:
        with av.open(str(path)) as c:
            rate = c.streams.video[0].average_rate if c.streams.video else None
            return float(rate) if rate else None
    except Exception:
        return None


def video_duration(path: pathlib.Path) -> tuple[float | None, float | None]:
    """(seconds, frame rate) of a video file's first video stream, from its header (None
    where the file does not say).

    Raises:
        DataError: not a regular file, or not a readable video.
    """
    import av

    inputs.regular_file(path)
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise DataError(f"{path}: no video stream")
            stream = container.streams.video[0]
            rate = float(stream.average_rate) if stream.average_rate else None
            if stream.duration is not None:
                return float(stream.duration * stream.time_base), rate
            return (container.duration / 1e6 if container.duration else None), rate
    except DataError:
        raise
    except Exception as e:  # PyAV raises its own error types per failure
        raise DataError(f"{path}: unreadable video ({e})") from None
