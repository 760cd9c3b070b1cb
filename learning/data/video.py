"""MP4 video decoded frame by frame through PyAV (its wheels bundle FFmpeg, dav1d for AV1).

Frames come one at a time with their presentation time, so a caller writes them out as
they come; nothing holds a whole video. Damaged input, an unexpected codec or a frame
size over the bound is a :class:`DataError` naming the file.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from learning.data.errors import DataError, DataTooLarge
from learning.data.frames import check_frame_size

CODECS = {"av1": "AV1", "h264": "H.264", "hevc": "H.265"}
"""Accepted video codecs (FFmpeg's canonical names): what LeRobot writes."""


def video_size(path: Path, field: str) -> tuple[int, int]:
    """(height, width) declared by the file's video stream, before decoding anything."""
    import av

    try:
        with av.open(str(path)) as container:
            stream = _video_stream(container, field)
            return int(stream.height), int(stream.width)
    except av.FFmpegError as err:
        detail = f"is not a readable MP4 video ({err.strerror or err}); is it truncated?"
        raise DataError(field, detail) from None


def video_frames(
    path: Path, field: str, channels: int, max_frames: int
) -> Iterator[tuple[float, np.ndarray]]:
    """(seconds, (H, W, channels) uint8) for each frame in presentation order."""
    import av

    try:
        with av.open(str(path)) as container:
            stream = _video_stream(container, field)
            height, width = int(stream.height), int(stream.width)
            check_frame_size(field, height, width)
            stream.thread_type = "AUTO"
            pixel_format = "rgb24" if channels == 3 else "gray"
            for count, frame in enumerate(container.decode(stream)):
                if count >= max_frames:
                    raise DataTooLarge(field, f"holds more than {max_frames} frames (a decompression bomb?)")
                if frame.pts is None:
                    raise DataError(field, f"frame {count} has no timestamp; re-encode the video")
                if (frame.height, frame.width) != (height, width):
                    size = f"{frame.height}x{frame.width}"
                    raise DataError(field, f"frame {count} is {size} but the video is {height}x{width}")
                array = frame.to_ndarray(format=pixel_format)
                yield float(frame.pts * stream.time_base), array.reshape(height, width, channels)
    except av.FFmpegError as err:
        detail = err.strerror or str(err)
        raise DataError(field, f"cannot be decoded ({detail}); the video is corrupt or truncated") from None


def _video_stream(container, field: str):  # type: ignore[no-untyped-def]
    if not container.streams.video:
        raise DataError(field, "holds no video stream")
    stream = container.streams.video[0]
    codec = stream.codec_context.codec.canonical_name
    if codec not in CODECS:
        accepted = ", ".join(CODECS.values())
        raise DataError(field, f"is encoded with {codec!r}, which is not accepted; re-encode as {accepted}")
    return stream
