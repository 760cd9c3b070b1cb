"""LeRobotDataset v3.0 and v2.1, uploaded as one .tar, .tar.gz or .zip of the dataset root.

Layout (huggingface/lerobot ``src/lerobot/datasets/utils.py``): ``meta/info.json`` names the
``codebase_version``, ``fps``, ``features`` and the ``data_path`` / ``video_path``
templates. Rows live in parquet files (``episode_index``, ``frame_index``, ``timestamp``,
``observation.state``, ``action``, ``next.reward``, ``next.done``); camera
``observation.images.<cam>`` is a ``video`` feature (MP4, AV1 or H.264) or an ``image``
column (PNG bytes in the parquet). v2.1 keeps one parquet and one MP4 per episode; v3.0
packs many episodes into each file, and ``meta/episodes/*.parquet`` says where each
episode's frames start in its video (``videos/<key>/from_timestamp``).

A row's frame is the one whose presentation time is within ``TOLERANCE_S`` of the row's
``timestamp`` (plus the episode's ``from_timestamp``), as lerobot matches them. Frames are
decoded one at a time straight into a staging file (``learning.data.frames.FrameFile``), so
no more than a block of frames is ever in memory.
"""

from __future__ import annotations

import json
import math
import string
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from learning.data.archive import ArchiveLimits, dataset_root, extract, member_path, remove_tree
from learning.data.demonstrations import CAMERA_NAME, Demonstrations
from learning.data.errors import DataError, DataTooLarge
from learning.data.formats import build_demonstrations, check_size
from learning.data.frames import FrameFile, decode_image
from learning.data.video import video_frames, video_size

VERSIONS = ("v2.1", "v3.0")
TOLERANCE_S = 1e-4
"""How far a frame's time may be from its row's timestamp (lerobot's default ``tolerance_s``)."""
MAX_ROWS = 100_000_000
CAMERA_PREFIX = "observation.images."
_ROW_COLUMNS = ("episode_index", "frame_index", "timestamp", "observation.state", "action", "next.reward",
                "next.done")  # fmt: skip


def read_lerobot(path: str | Path, limits: ArchiveLimits | None = None) -> Demonstrations:
    """Unpack the archive next to ``path``, read the dataset, remove what was unpacked."""
    path = Path(path)
    workdir = Path(tempfile.mkdtemp(dir=path.parent, prefix=".lerobot-"))
    try:
        extract(path, workdir, limits or ArchiveLimits())
        return read_lerobot_root(dataset_root(workdir), staging=path.parent)
    finally:
        remove_tree(workdir)


def read_lerobot_root(root: Path, staging: Path) -> Demonstrations:
    """A LeRobotDataset directory; frames are staged (then mapped) in ``staging``."""
    info = _Info.load(root)
    rows = _Rows.load(root, info)
    images = {}
    for camera in info.cameras:
        with FrameFile(staging, camera.key, (rows.count, *camera.shape)) as frames:
            if camera.video:
                _decode_videos(root, info, rows, camera, frames)
            else:
                _decode_image_column(rows, camera, frames)
            images[camera.name] = frames.finish()
    return build_demonstrations(
        rows.columns.get("observation.state", np.zeros((rows.count, 0), np.float32)),
        rows.columns.get("action"),
        episode_ids=rows.episode_index,
        rewards=rows.columns.get("next.reward"),
        terminals=rows.columns.get("next.done"),
        images=images,
    )


# --- meta/info.json -----------------------------------------------------------------------------


@dataclass(frozen=True)
class _Camera:
    key: str
    name: str
    shape: tuple[int, int, int]
    video: bool


@dataclass(frozen=True)
class _Info:
    version: str
    fps: float
    chunks_size: int
    data_path: str
    video_path: str | None
    cameras: list[_Camera]
    features: dict[str, Any]

    @classmethod
    def load(cls, root: Path) -> _Info:
        where = "meta/info.json"
        try:
            with open(root / "meta" / "info.json", "rb") as f:
                info = json.loads(f.read(16 << 20))
        except (OSError, ValueError, RecursionError) as err:
            raise DataError(where, f"is not readable JSON ({err})") from None
        if not isinstance(info, dict):
            raise DataError(where, "must be a JSON object")
        version = info.get("codebase_version")
        if version not in VERSIONS:
            raise DataError(
                f"{where} codebase_version",
                f"is {version!r}; accepted: {', '.join(VERSIONS)} (convert others with lerobot's scripts)",
            )
        fps = info.get("fps")
        if not isinstance(fps, int | float) or isinstance(fps, bool) or not 0 < fps < 10_000:
            raise DataError(f"{where} fps", f"is {fps!r}; expected a positive number")
        features = info.get("features")
        if not isinstance(features, dict) or not all(isinstance(v, dict) for v in features.values()):
            raise DataError(f"{where} features", "must be an object of feature descriptions")
        chunks_size = info.get("chunks_size", 1000)
        if not isinstance(chunks_size, int) or chunks_size < 1:
            raise DataError(f"{where} chunks_size", f"is {chunks_size!r}; expected a positive integer")
        data_path, video_path = info.get("data_path"), info.get("video_path")
        if not isinstance(data_path, str):
            raise DataError(f"{where} data_path", "must be a path template string")
        kinds = ("video", "image")
        cameras = [_camera(key, spec) for key, spec in sorted(features.items()) if spec.get("dtype") in kinds]
        if any(c.video for c in cameras) and not isinstance(video_path, str):
            raise DataError(f"{where} video_path", "must be a path template string when features hold videos")
        for key in ("observation.state", "action"):
            if key in features and not _numeric(features[key]):
                detail = f"has dtype {features[key].get('dtype')!r}; expected numbers"
                raise DataError(f"{where} features.{key}", detail)
        return cls(version, float(fps), chunks_size, data_path, video_path, cameras, features)


def _numeric(spec: dict) -> bool:
    return str(spec.get("dtype")).startswith(("float", "int", "uint", "bool"))


def _camera(key: str, spec: dict) -> _Camera:
    where = f"meta/info.json features.{key}"
    name = key.removeprefix(CAMERA_PREFIX) if key.startswith(CAMERA_PREFIX) else key.rsplit(".", 1)[-1]
    if not CAMERA_NAME.fullmatch(name):
        raise DataError(where, f"gives camera name {name!r}: 1-64 letters, digits, '_' or '-'")
    shape, names = spec.get("shape"), spec.get("names")
    if not (isinstance(shape, list) and len(shape) == 3 and all(isinstance(n, int) and n > 0 for n in shape)):
        raise DataError(where, f"has shape {shape!r}; expected [height, width, channels]")
    channels_first = names[:1] == ["channels"] if isinstance(names, list) else shape[0] in (1, 3)
    if channels_first:
        shape = [shape[1], shape[2], shape[0]]
    height, width, channels = shape
    if channels not in (1, 3):
        raise DataError(where, f"has {channels} channels; 1 (grey) or 3 (RGB) accepted")
    return _Camera(key, name, (height, width, channels), spec["dtype"] == "video")


def _template(root: Path, template: str, where: str, **fields: Any) -> Path:
    """A path template filled in (plain ``{name}`` / ``{name:03d}`` fields only) inside ``root``."""
    for _, name, spec, conversion in string.Formatter().parse(template):
        plain = not conversion and all(c in "0123456789d" for c in spec or "")
        if name is not None and (name not in fields or not plain):
            allowed = ", ".join(fields)
            raise DataError(where, f"template {template!r} has field {{{name}}}; allowed: {allowed}")
    return member_path(root, template.format(**fields))


# --- parquet rows ---------------------------------------------------------------------------------


@dataclass
class _Rows:
    """Every row, in (episode, frame) order; ``order`` maps file order to that order."""

    files: list[Path]
    episode_index: np.ndarray
    timestamp: np.ndarray
    columns: dict[str, np.ndarray]
    order: np.ndarray
    """Final row of each row in file order."""

    @property
    def count(self) -> int:
        return len(self.episode_index)

    def episodes(self) -> Iterable[tuple[int, np.ndarray]]:
        """(episode_index, its final rows) for each episode, in order."""
        bounds = np.flatnonzero(np.diff(self.episode_index)) + 1
        for rows in np.split(np.arange(self.count), bounds):
            yield int(self.episode_index[rows[0]]), rows

    @classmethod
    def load(cls, root: Path, info: _Info) -> _Rows:
        data = root / "data"
        files = sorted(p for p in data.rglob("*.parquet") if p.is_file()) if data.is_dir() else []
        if not files:
            raise DataError("data", "holds no parquet files; LeRobotDataset rows live in data/**/*.parquet")
        wanted = [c for c in _ROW_COLUMNS if c in info.features or c in _REQUIRED]
        tables = [_read_table(root, f, wanted) for f in files]
        total = sum(len(next(iter(t.values()), ())) for t in tables)
        if total == 0:
            raise DataError("data", "holds no rows: the dataset is empty")
        if total > MAX_ROWS:
            raise DataTooLarge("data", f"holds {total} rows; at most {MAX_ROWS}")
        merged = {name: _concat(name, [t[name] for t in tables if name in t]) for name in tables[0]}
        for name in tables[0]:
            if any(name not in t for t in tables):
                raise DataError("data", f"column {name} is in some parquet files but not others")
        if "episode_index" not in merged:
            raise DataError("data", "has no episode_index column")
        episodes = merged.pop("episode_index").astype(np.int64).reshape(-1)
        frame = merged.pop("frame_index", None)
        timestamp = merged.pop("timestamp", None)
        if timestamp is None:
            timestamp = (frame if frame is not None else np.zeros(total)) / info.fps
        key = frame.reshape(-1) if frame is not None else timestamp.reshape(-1)
        order = np.lexsort((key, episodes))
        final = np.empty(total, np.int64)
        final[order] = np.arange(total)
        columns = {name: values[order] for name, values in merged.items()}
        return cls(files, episodes[order], timestamp.reshape(-1)[order].astype(np.float64), columns, final)


_REQUIRED = ("episode_index", "timestamp")


def _read_table(root: Path, path: Path, columns: list[str]) -> dict[str, np.ndarray]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    where = str(path.relative_to(root))
    try:
        parquet = pq.ParquetFile(path)
        present = [c for c in columns if c in parquet.schema_arrow.names]
        check_size(where, (parquet.metadata.num_rows, max(1, len(present))), 8)
        table = parquet.read(columns=present)
    except (pa.ArrowException, OSError, ValueError) as err:
        raise DataError(where, f"is not a readable parquet file ({err})") from None
    return {name: _column(f"{where} {name}", table[name]) for name in present}


def _column(where: str, column: Any) -> np.ndarray:
    """A parquet column as (rows,) or (rows, width) numbers."""
    import pyarrow as pa

    if column.null_count:
        raise DataError(where, "holds nulls; every row needs a value")
    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    kind = array.type
    if pa.types.is_list(kind) or pa.types.is_fixed_size_list(kind) or pa.types.is_large_list(kind):
        lengths = array.value_lengths().to_numpy(zero_copy_only=False) if len(array) else np.zeros(0)
        if len(array) and (lengths != lengths[0]).any():
            raise DataError(where, "rows have different lengths; expected a fixed-size vector per row")
        values = array.flatten().to_numpy(zero_copy_only=False)
        out = values.reshape(len(array), -1 if len(array) else 0)
    else:
        out = array.to_numpy(zero_copy_only=False)
    if out.dtype.kind not in "biuf":
        raise DataError(where, f"holds {array.type}; expected numbers")
    return out


def _concat(name: str, parts: list[np.ndarray]) -> np.ndarray:
    if any(p.shape[1:] != parts[0].shape[1:] for p in parts):
        raise DataError("data", f"column {name} has different widths in different parquet files")
    return np.concatenate(parts)


# --- cameras ----------------------------------------------------------------------------------------


@dataclass
class _Segment:
    """One episode's rows within one video file."""

    episode: int
    start: float
    end: float
    times: np.ndarray
    rows: np.ndarray
    matched: int = 0


def _decode_videos(root: Path, info: _Info, rows: _Rows, camera: _Camera, frames: FrameFile) -> None:
    files: dict[Path, list[_Segment]] = {}
    placement = _v30_placement(root, camera) if info.version == "v3.0" else {}
    for episode, final_rows in rows.episodes():
        where = f"{camera.key} episode {episode}"
        if info.version == "v3.0":
            if episode not in placement:
                raise DataError("meta/episodes", f"has no row for episode {episode} ({camera.key})")
            chunk, file_index, start, end = placement[episode]
            end = start + len(final_rows) / info.fps if math.isinf(end) else end  # no to_timestamp
            fields = {"video_key": camera.key, "chunk_index": chunk, "file_index": file_index}
        else:
            chunk, start, end = episode // info.chunks_size, 0.0, math.inf
            fields = {"video_key": camera.key, "episode_chunk": chunk, "episode_index": episode}
        path = _template(root, str(info.video_path), "meta/info.json video_path", **fields)
        if not path.is_file():
            raise DataError(where, f"video {path.relative_to(root)} is missing from the archive")
        times = start + rows.timestamp[final_rows]
        if (np.diff(times) <= 0).any():
            raise DataError(where, "timestamps do not increase from row to row")
        files.setdefault(path, []).append(_Segment(episode, start, end, times, final_rows))
    for path, segments in files.items():
        _match_file(root, path, sorted(segments, key=lambda s: s.start), camera, frames)


def _v30_placement(root: Path, camera: _Camera) -> dict[int, tuple[int, int, float, float]]:
    """episode -> (chunk, file, from_timestamp, to_timestamp) of a camera's video (v3.0)."""
    prefix = f"videos/{camera.key}/"
    names = ["episode_index", prefix + "chunk_index", prefix + "file_index", prefix + "from_timestamp",
             prefix + "to_timestamp"]  # fmt: skip
    meta = root / "meta" / "episodes"
    files = sorted(meta.rglob("*.parquet")) if meta.is_dir() else []
    if not files:
        raise DataError("meta/episodes", "is missing: v3.0 keeps each episode's video placement there")
    placement = {}
    for path in files:
        table = _read_table(root, path, names)
        missing = [n for n in names[:4] if n not in table]
        if missing:
            raise DataError(str(path.relative_to(root)), f"has no column {missing[0]}")
        ends = table.get(names[4], np.full(len(table[names[0]]), math.inf))
        columns = [table[n].reshape(-1) for n in names[:4]] + [ends.reshape(-1)]
        for ep, chunk, file_index, start, end in zip(*columns, strict=True):
            placement[int(ep)] = (int(chunk), int(file_index), float(start), float(end))
    return placement


def _match_file(root: Path, path: Path, segments: list[_Segment], camera: _Camera, frames: FrameFile) -> None:
    """Decode one video once, writing each frame to the row whose time it matches."""
    where = f"{camera.key} {path.relative_to(root)}"
    height, width = video_size(path, where)
    if (height, width) != camera.shape[:2]:
        raise DataError(
            where,
            f"is {height}x{width} (episode {segments[0].episode}) but camera {camera.name}'s frames are"
            f" {camera.shape[0]}x{camera.shape[1]} (meta/info.json, and every other episode)",
        )
    expected = sum(len(s.times) for s in segments)
    index, tol, decoded = 0, TOLERANCE_S, 0
    for time, frame in video_frames(path, where, camera.shape[2], max_frames=2 * expected + 1000):
        decoded += 1
        while index < len(segments) and time >= segments[index].end - tol:
            _check_complete(where, segments[index], decoded)
            index += 1
        if index == len(segments) or time < segments[index].start - tol:
            continue  # between or after this file's episodes
        segment = segments[index]
        if segment.matched == len(segment.times):
            detail = f"has more frames than episode {segment.episode}'s {len(segment.times)} rows"
            raise DataError(where, detail)
        want = segment.times[segment.matched]
        if abs(time - want) > tol:
            row = segment.matched
            raise DataError(
                where,
                f"frame at {time:.4f} s matches no row of episode {segment.episode} (its row {row} is at"
                f" {want:.4f} s; tolerance {tol} s): the frame count or timestamps do not match the rows",
            )
        frames.write(int(segment.rows[segment.matched]), frame)
        segment.matched += 1
    for segment in segments[index:]:
        _check_complete(where, segment, decoded)


def _check_complete(where: str, segment: _Segment, decoded: int) -> None:
    if segment.matched != len(segment.times):
        raise DataError(
            where,
            f"has frames for {segment.matched} of episode {segment.episode}'s {len(segment.times)} rows"
            f" ({decoded} frames decoded): the frame count does not match the rows",
        )


def _decode_image_column(rows: _Rows, camera: _Camera, frames: FrameFile) -> None:
    """PNG/JPEG bytes stored in the parquet (``image`` features), batch by batch."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    source = 0
    for path in rows.files:
        try:
            batches = pq.ParquetFile(path).iter_batches(batch_size=256, columns=[camera.key])
            for batch in batches:
                column = batch.column(0)
                data = column.field("bytes") if pa.types.is_struct(column.type) else column
                for value in data.to_pylist():
                    where = f"{camera.key} row {source} of {path.name}"
                    if not isinstance(value, bytes):
                        raise DataError(where, "holds no image bytes")
                    frame = decode_image(value, where)
                    if frame.shape != camera.shape:
                        raise DataError(where, f"is {frame.shape}; the camera's frames are {camera.shape}")
                    frames.write(int(rows.order[source]), frame)
                    source += 1
        except (pa.ArrowException, OSError, KeyError) as err:
            raise DataError(f"{camera.key} in {path.name}", f"cannot be read ({err})") from None
