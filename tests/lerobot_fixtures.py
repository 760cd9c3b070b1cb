"""LeRobotDataset v3.0 / v2.1 trees written by the tests themselves (pyarrow + PyAV), and archives.

``write_lerobot(root, ...)`` writes a dataset root and returns what it holds (the arrays,
with each row's expected frame level); ``archive(root, out, kind)`` packs it as the user
would upload it. Frames are flat grey-ish images whose brightness encodes the row
(``frame_level``), so a test can check which frame landed on which row through a lossy codec.
"""

from __future__ import annotations

import io
import json
import tarfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class LeRobotData:
    """What a fixture holds, rows in (episode, frame) order."""

    state: np.ndarray | None
    actions: np.ndarray
    rewards: np.ndarray
    episode_ids: np.ndarray
    levels: np.ndarray
    """(T,) the brightness each row's frame was drawn with (``frame_level``)."""
    images: dict[str, np.ndarray]
    """camera -> the (T, H, W, C) frames as encoded (before any lossy codec)."""


def frame_level(row: int) -> int:
    """The brightness of row ``row``'s frame: distinct for neighbouring rows, far from 0 and 255."""
    return 30 + (row * 37) % 190


def _frame(row: int, shape: tuple[int, int, int], camera_index: int) -> np.ndarray:
    frame = np.full(shape, frame_level(row), np.uint8)
    frame[: shape[0] // 4, : shape[1] // 4] = 255 - 100 * camera_index  # a corner tells cameras apart
    return frame


def write_lerobot(
    root: Path,
    *,
    version: str = "v3.0",
    episodes: int = 3,
    length: int | list[int] = 12,
    cameras: dict[str, tuple[int, int, int]] | None = None,
    codec: str = "libsvtav1",
    state_dim: int = 6,
    action_dim: int = 2,
    fps: int = 10,
    image_column: bool = False,
    episodes_per_file: int = 2,
    seed: int = 0,
    state: np.ndarray | None = None,
    actions: np.ndarray | None = None,
    images: dict[str, np.ndarray] | None = None,
) -> LeRobotData:
    """A LeRobotDataset tree at ``root``: ``cameras`` (default ``{"top": (64, 64, 3)}``) as MP4
    video in ``codec`` (libsvtav1 for AV1, libx264 for H.264), or PNG image columns with
    ``image_column``; ``state_dim`` 0 leaves ``observation.state`` out. v3.0 packs
    ``episodes_per_file`` episodes into each data and video file. ``state`` (T, state_dim),
    ``actions`` (T, action_dim) and ``images`` {cam: (T, H, W, C) uint8} replace the made-up
    ones (e.g. real rollouts, to train on); T must be the sum of the episode lengths."""
    if images is not None:
        cameras = {cam: tuple(frames.shape[1:]) for cam, frames in images.items()}
    cameras = {"top": (64, 64, 3)} if cameras is None else cameras
    lengths = [length] * episodes if isinstance(length, int) else list(length)
    rng = np.random.default_rng(seed)
    total = sum(lengths)
    episode_ids = np.repeat(np.arange(len(lengths)), lengths)
    frame_index = np.concatenate([np.arange(n) for n in lengths])
    if state is None:
        state = rng.normal(size=(total, state_dim)).astype(np.float32) if state_dim else None
    state = None if state is None or state.shape[1] == 0 else state
    state_dim = 0 if state is None else state.shape[1]
    if actions is None:
        actions = rng.uniform(-1, 1, size=(total, action_dim)).astype(np.float32)
    actions = np.asarray(actions, np.float32).reshape(total, -1)
    action_dim = actions.shape[1]
    rewards = rng.normal(size=total).astype(np.float32)
    if images is None:
        images = {
            cam: np.stack([_frame(r, shape, i) for r in range(total)])
            for i, (cam, shape) in enumerate(cameras.items())
        }
    columns = {
        "episode_index": episode_ids, "frame_index": frame_index, "index": np.arange(total),
        "timestamp": (frame_index / fps).astype(np.float32), "task_index": np.zeros(total, np.int64),
        "action": actions, "next.reward": rewards,
    }  # fmt: skip
    if state is not None:
        columns["observation.state"] = np.asarray(state, np.float32)
    if image_column:
        for cam, frames in images.items():
            columns[f"observation.images.{cam}"] = [_png(f) for f in frames]
    _write_info(root, version, fps, lengths, cameras, state_dim, action_dim, image_column)
    starts = np.concatenate([[0], np.cumsum(lengths)])
    if version == "v2.1":
        _write_v21(root, columns, starts, images, codec, fps, image_column)
    else:
        _write_v30(root, columns, starts, images, codec, fps, image_column, episodes_per_file)
    levels = np.array([frame_level(r) for r in range(total)])
    return LeRobotData(state, actions, rewards, episode_ids, levels, images)


def _png(frame: np.ndarray) -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(frame[:, :, 0] if frame.shape[2] == 1 else frame).save(out, format="PNG")
    return out.getvalue()


def _write_info(root, version, fps, lengths, cameras, state_dim, action_dim, image_column) -> None:  # type: ignore[no-untyped-def]
    features = {
        "action": {"dtype": "float32", "shape": [action_dim], "names": None},
        "next.reward": {"dtype": "float32", "shape": [1], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    if state_dim:
        features["observation.state"] = {"dtype": "float32", "shape": [state_dim], "names": None}
    for cam, shape in cameras.items():
        features[f"observation.images.{cam}"] = {
            "dtype": "image" if image_column else "video",
            "shape": list(shape),
            "names": ["height", "width", "channels"],
        }
    if version == "v2.1":
        paths = {
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            "total_chunks": 1,
            "total_videos": 0 if image_column else len(lengths) * len(cameras),
        }
    else:
        paths = {
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
        }
    if image_column:
        paths["video_path"] = None
    info = {
        "codebase_version": version, "robot_type": "test", "total_episodes": len(lengths),
        "total_frames": int(sum(lengths)), "total_tasks": 1, "chunks_size": 1000, "fps": fps,
        "splits": {"train": f"0:{len(lengths)}"}, **paths, "features": features,
    }  # fmt: skip
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))


def _table(columns: dict, rows: slice):  # type: ignore[no-untyped-def]
    import pyarrow as pa

    out = {}
    for name, values in columns.items():
        part = values[rows]
        if name.startswith("observation.images."):
            out[name] = pa.array([{"bytes": b, "path": None} for b in part],
                                 type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]))  # fmt: skip
        elif isinstance(part, np.ndarray) and part.ndim == 2:
            out[name] = pa.array(list(part), type=pa.list_(pa.from_numpy_dtype(part.dtype)))
        else:
            out[name] = pa.array(part)
    return pa.table(out)


def write_video(path: Path, frames: np.ndarray, codec: str, fps: int) -> None:
    """Encode (n, H, W, C) uint8 frames as an MP4, frame i at i / fps seconds."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=fps)
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = "yuv420p"
        if codec == "libsvtav1":
            stream.options = {"preset": "12"}
        for frame in frames:
            rgb = np.repeat(frame, 3, axis=2) if frame.shape[2] == 1 else frame
            picture = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
            for packet in stream.encode(picture):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _write_v21(root, columns, starts, images, codec, fps, image_column) -> None:  # type: ignore[no-untyped-def]
    import pyarrow.parquet as pq

    episodes = []
    for ep in range(len(starts) - 1):
        rows = slice(starts[ep], starts[ep + 1])
        path = root / f"data/chunk-000/episode_{ep:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_table(columns, rows), path)
        if not image_column:
            for cam, frames in images.items():
                key = f"observation.images.{cam}"
                write_video(root / f"videos/chunk-000/{key}/episode_{ep:06d}.mp4", frames[rows], codec, fps)
        episodes.append({"episode_index": ep, "tasks": ["test"], "length": int(starts[ep + 1] - starts[ep])})
    (root / "meta" / "episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
    (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "test"}) + "\n")


def _write_v30(root, columns, starts, images, codec, fps, image_column, per_file):  # type: ignore[no-untyped-def]
    import pyarrow as pa
    import pyarrow.parquet as pq

    count = len(starts) - 1
    names = ("episode_index", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index",
             "data/file_index")  # fmt: skip
    meta: dict[str, list] = {name: [] for name in names}
    for cam in images if not image_column else []:
        for suffix in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"):
            meta[f"videos/observation.images.{cam}/{suffix}"] = []
    for file_index, first in enumerate(range(0, count, per_file)):
        last = min(first + per_file, count)
        rows = slice(starts[first], starts[last])
        path = root / f"data/chunk-000/file-{file_index:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_table(columns, rows), path)
        for cam, frames in images.items() if not image_column else []:
            key = f"observation.images.{cam}"
            write_video(root / f"videos/{key}/chunk-000/file-{file_index:03d}.mp4", frames[rows], codec, fps)
        for ep in range(first, last):
            meta["episode_index"].append(ep)
            meta["length"].append(int(starts[ep + 1] - starts[ep]))
            meta["dataset_from_index"].append(int(starts[ep]))
            meta["dataset_to_index"].append(int(starts[ep + 1]))
            meta["data/chunk_index"].append(0)
            meta["data/file_index"].append(file_index)
            for cam in images if not image_column else []:
                prefix = f"videos/observation.images.{cam}/"
                meta[prefix + "chunk_index"].append(0)
                meta[prefix + "file_index"].append(file_index)
                meta[prefix + "from_timestamp"].append(float(starts[ep] - starts[first]) / fps)
                meta[prefix + "to_timestamp"].append(float(starts[ep + 1] - starts[first]) / fps)
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(meta), path)
    pq.write_table(pa.table({"task_index": [0], "task": ["test"]}), root / "meta" / "tasks.parquet")


def archive(root: Path, out: Path, kind: str = "tar.gz", top_folder: str | None = "dataset") -> Path:
    """Pack ``root`` as ``kind`` (tar, tar.gz or zip), under one ``top_folder`` or at the top."""
    files = sorted(p for p in root.rglob("*") if p.is_file())
    prefix = f"{top_folder}/" if top_folder else ""
    if kind == "zip":
        with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
            for p in files:
                z.write(p, prefix + p.relative_to(root).as_posix())
    else:
        with tarfile.open(out, "w:gz" if kind == "tar.gz" else "w") as t:
            for p in files:
                t.add(p, prefix + p.relative_to(root).as_posix())
    return out


def lerobot_archive(tmp_path: Path, kind: str = "tar.gz", **options) -> tuple[Path, LeRobotData]:  # type: ignore[no-untyped-def]
    """``write_lerobot`` into ``tmp_path/lerobot`` then ``archive`` it: the upload and its contents."""
    root = tmp_path / "lerobot"
    data = write_lerobot(root, **options)
    return archive(root, tmp_path / f"lerobot.{kind}", kind), data
