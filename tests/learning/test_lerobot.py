"""LeRobotDataset v3.0 / v2.1 archives: reading (video and image columns) and every rejection."""

import io
import json
import os
import stat
import zipfile

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from learning.data import frames as frames_module
from learning.data.archive import ArchiveLimits
from learning.data.detect import detect_format
from learning.data.errors import DataError, DataTooLarge
from learning.data.loading import load_demonstrations
from learning.data.video import video_frames
from tests.lerobot_fixtures import archive, lerobot_archive, write_lerobot, write_video

SMALL = {"top": (16, 16, 3)}


def _read(path, limits=None):
    demos, fmt = load_demonstrations(path, archive_limits=limits)
    assert fmt == "lerobot"
    return demos


def _levels(frames: np.ndarray) -> np.ndarray:
    return frames[:, frames.shape[1] // 2 :, frames.shape[2] // 2 :, 0].mean(axis=(1, 2))


def _leftovers(tmp_path) -> list[str]:
    return sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("."))


class TestRead:
    @pytest.mark.parametrize("version", ["v3.0", "v2.1"])
    @pytest.mark.parametrize(
        ("kind", "codec"), [("tar.gz", "libsvtav1"), ("zip", "libx264"), ("tar", "libsvtav1")]
    )
    def test_video_frames_land_on_their_rows(self, tmp_path, version, kind, codec):
        cameras = {"top": (32, 32, 3), "wrist": (16, 24, 1)}
        path, data = lerobot_archive(tmp_path, kind, version=version, codec=codec, cameras=cameras,
                                     length=[5, 9, 6, 7], episodes_per_file=3)  # fmt: skip
        demos = _read(path)
        assert demos.image_shapes == {"top": (32, 32, 3), "wrist": (16, 24, 1)}
        assert demos.num_episodes == 4 and demos.num_transitions == 27
        for cam in cameras:
            assert demos.images[cam].dtype == np.uint8
            assert np.abs(_levels(demos.images[cam]) - data.levels).max() < 6
        np.testing.assert_array_equal(demos.observations, data.state)
        np.testing.assert_array_equal(demos.actions, data.actions)
        np.testing.assert_array_equal(demos.rewards, data.rewards)
        np.testing.assert_array_equal(demos.episode_ids, data.episode_ids)
        assert _leftovers(tmp_path) == []

    @pytest.mark.parametrize("version", ["v3.0", "v2.1"])
    def test_png_image_columns_are_exact(self, tmp_path, version):
        path, data = lerobot_archive(tmp_path, "tar", version=version, image_column=True,
                                     cameras={"top": (12, 10, 3), "grey": (8, 8, 1)})  # fmt: skip
        demos = _read(path)
        for cam, frames in data.images.items():
            np.testing.assert_array_equal(demos.images[cam], frames)

    def test_without_state_or_top_folder(self, tmp_path):
        root = tmp_path / "r"
        data = write_lerobot(root, codec="libx264", state_dim=0, cameras=SMALL)
        demos = _read(archive(root, tmp_path / "a.zip", "zip", top_folder=None))
        assert demos.observations.shape == (36, 0) and demos.image_shapes == {"top": (16, 16, 3)}
        assert np.abs(_levels(demos.images["top"]) - data.levels).max() < 6

    def test_detected_by_content_not_name(self, tmp_path):
        path, _ = lerobot_archive(tmp_path, "tar.gz", codec="libx264", cameras=SMALL)
        renamed = path.rename(tmp_path / "upload.npz")
        assert detect_format(renamed) == "lerobot"


def _root(tmp_path, **options):
    root = tmp_path / "r"
    options = {"codec": "libx264", "cameras": SMALL, **options}
    return root, write_lerobot(root, **options)


def _rejects(tmp_path, root, *fragments, error=DataError, kind="tar.gz"):
    with pytest.raises(error) as caught:
        _read(archive(root, tmp_path / f"a.{kind}", kind))
    for fragment in fragments:
        assert fragment in str(caught.value), caught.value
    assert _leftovers(tmp_path) == []
    return caught.value


class TestRejectVideo:
    def test_fewer_frames_than_rows(self, tmp_path):
        root, data = _root(tmp_path, version="v2.1", episodes=2, length=8)
        video = root / "videos/chunk-000/observation.images.top/episode_000001.mp4"
        write_video(video, data.images["top"][8:14], "libx264", 10)
        _rejects(tmp_path, root, "episode 1", "6 of episode 1's 8 rows", "frame count")

    def test_more_frames_than_rows(self, tmp_path):
        root, data = _root(tmp_path, version="v2.1", episodes=2, length=8)
        video = root / "videos/chunk-000/observation.images.top/episode_000000.mp4"
        write_video(video, np.concatenate([data.images["top"][:8]] * 2), "libx264", 10)
        _rejects(tmp_path, root, "more frames than episode 0's 8 rows")

    def test_camera_shape_changes_between_episodes(self, tmp_path):
        root, _ = _root(tmp_path, version="v2.1", episodes=3, length=4)
        video = root / "videos/chunk-000/observation.images.top/episode_000002.mp4"
        write_video(video, np.zeros((4, 32, 32, 3), np.uint8), "libx264", 10)
        _rejects(tmp_path, root, "is 32x32 (episode 2)", "16x16")

    def test_unknown_codec(self, tmp_path):
        root, data = _root(tmp_path, version="v2.1", episodes=1, length=4)
        video = root / "videos/chunk-000/observation.images.top/episode_000000.mp4"
        write_video(video, data.images["top"], "mpeg4", 10)
        _rejects(tmp_path, root, "'mpeg4'", "AV1", "H.264")

    @pytest.mark.parametrize("damage", ["truncate", "garbage"])
    def test_corrupt_video(self, tmp_path, damage):
        root, _ = _root(tmp_path, version="v3.0", episodes=2, length=6)
        video = next((root / "videos").rglob("*.mp4"))
        content = video.read_bytes()
        damaged = content[: len(content) // 2] if damage == "truncate" else bytes(len(content))
        video.write_bytes(damaged)
        _rejects(tmp_path, root, "file-000.mp4")

    def test_v30_from_timestamp_is_honoured(self, tmp_path):
        root, _ = _root(tmp_path, version="v3.0", episodes=2, length=6, episodes_per_file=2)
        path = root / "meta/episodes/chunk-000/file-000.parquet"
        table = pq.read_table(path).to_pydict()
        table["videos/observation.images.top/from_timestamp"][1] += 0.05  # half a frame off
        pq.write_table(pa.table(table), path)
        _rejects(tmp_path, root, "matches no row of episode 1", "tolerance")

    def test_v30_without_to_timestamp_ends_episodes_by_length(self, tmp_path):
        root, data = _root(tmp_path, version="v3.0", episodes=4, length=[5, 6, 7, 8], episodes_per_file=4)
        path = root / "meta/episodes/chunk-000/file-000.parquet"
        pq.write_table(pq.read_table(path).drop(["videos/observation.images.top/to_timestamp"]), path)
        demos = _read(archive(root, tmp_path / "a.tar", "tar"))
        assert np.abs(_levels(demos.images["top"]) - data.levels).max() < 6

    def test_v30_needs_episode_metadata(self, tmp_path):
        root, _ = _root(tmp_path, version="v3.0")
        for p in (root / "meta" / "episodes").rglob("*.parquet"):
            p.unlink()
        _rejects(tmp_path, root, "meta/episodes")

    def test_frame_count_bound(self, tmp_path):
        path = tmp_path / "v.mp4"
        write_video(path, np.zeros((12, 16, 16, 3), np.uint8), "libx264", 10)
        with pytest.raises(DataTooLarge, match="more than 5 frames"):
            list(video_frames(path, "v", 3, max_frames=5))

    def test_frame_size_bound(self, tmp_path, monkeypatch):
        root, _ = _root(tmp_path, episodes=1, length=4)
        monkeypatch.setattr(frames_module, "MAX_FRAME_PIXELS", 100)
        _rejects(tmp_path, root, "at most 100 pixels", error=DataTooLarge)


class TestRejectLayout:
    def test_missing_info_json(self, tmp_path):
        root, _ = _root(tmp_path)
        (root / "meta" / "info.json").unlink()
        _rejects(tmp_path, root, "meta/info.json", "is missing")

    @pytest.mark.parametrize("version", ["v2.0", "v1.6", None])
    def test_unsupported_version(self, tmp_path, version):
        root, _ = _root(tmp_path)
        info = json.loads((root / "meta/info.json").read_text())
        (root / "meta/info.json").write_text(json.dumps(info | {"codebase_version": version}))
        _rejects(tmp_path, root, "codebase_version", "v2.1, v3.0")

    def test_template_fields_are_plain(self, tmp_path):
        root, _ = _root(tmp_path)
        info = json.loads((root / "meta/info.json").read_text())
        info["video_path"] = "videos/{video_key.__class__}/x.mp4"
        (root / "meta/info.json").write_text(json.dumps(info))
        _rejects(tmp_path, root, "video_path", "template")

    def test_template_cannot_escape(self, tmp_path):
        root, _ = _root(tmp_path)
        info = json.loads((root / "meta/info.json").read_text())
        info["video_path"] = "../../{video_key}.mp4"
        (root / "meta/info.json").write_text(json.dumps(info))
        _rejects(tmp_path, root, "'..'")

    def test_no_parquet(self, tmp_path):
        root, _ = _root(tmp_path)
        for p in (root / "data").rglob("*.parquet"):
            p.unlink()
        _rejects(tmp_path, root, "no parquet files")


def _zip_with(tmp_path, name: str, *, mode: int = 0o100644, data: bytes = b"x", count: int = 1) -> object:
    root, _ = _root(tmp_path, episodes=1, length=4)
    path = archive(root, tmp_path / "a.zip", "zip")
    with zipfile.ZipFile(path, "a", zipfile.ZIP_DEFLATED) as z:
        for i in range(count):
            info = zipfile.ZipInfo(name if count == 1 else f"{name}{i}")
            info.external_attr = mode << 16
            info.compress_type = zipfile.ZIP_DEFLATED
            z.writestr(info, data)
    return path


class TestRejectArchive:
    @pytest.mark.parametrize(
        ("name", "fragment"),
        [("../x", "'..'"), ("/etc/x", "absolute"), ("C:/x", "absolute"), ("dataset/../../x", "'..'")],
    )
    def test_escaping_names(self, tmp_path, name, fragment):
        with pytest.raises(DataError, match=fragment):
            _read(_zip_with(tmp_path, name))
        assert _leftovers(tmp_path) == [] and not (tmp_path.parent / "x").exists()

    def test_symlink_in_zip(self, tmp_path):
        with pytest.raises(DataError, match="is a link"):
            _read(_zip_with(tmp_path, "dataset/meta/evil", mode=stat.S_IFLNK | 0o777, data=b"/etc/passwd"))
        assert _leftovers(tmp_path) == []

    def test_too_many_members(self, tmp_path):
        path = _zip_with(tmp_path, "dataset/extra/f", count=50)
        with pytest.raises(DataTooLarge, match="members"):
            _read(path, ArchiveLimits(max_members=40))
        assert _leftovers(tmp_path) == []

    def test_total_size_bound(self, tmp_path):
        path = _zip_with(tmp_path, "dataset/big.bin", data=os.urandom(300_000))
        with pytest.raises(DataTooLarge, match="unpacked"):
            _read(path, ArchiveLimits(max_bytes=200_000))
        assert _leftovers(tmp_path) == []

    def test_compression_ratio_bound(self, tmp_path):
        path = _zip_with(tmp_path, "dataset/zeros.bin", data=bytes(5_000_000))
        with pytest.raises(DataTooLarge, match="times its compressed size"):
            _read(path, ArchiveLimits(ratio_floor=1_000_000))
        assert _leftovers(tmp_path) == []

    def test_tar_gz_ratio_bound(self, tmp_path):
        import tarfile

        root, _ = _root(tmp_path, episodes=1, length=4)
        (root / "zeros.bin").write_bytes(bytes(5_000_000))
        path = tmp_path / "a.tar.gz"
        with tarfile.open(path, "w:gz") as t:
            t.add(root, "dataset")
        with pytest.raises(DataTooLarge, match="times its compressed size"):
            _read(path, ArchiveLimits(ratio_floor=1_000_000))

    def test_a_zip_of_npy_members_is_still_an_npz(self, tmp_path):
        buf = io.BytesIO()
        np.savez(buf, observations=np.ones((3, 2)))
        (tmp_path / "d.zip").write_bytes(buf.getvalue())
        assert detect_format(tmp_path / "d.zip") == "npz"
