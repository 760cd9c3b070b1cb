"""Camera frames in Demonstrations: checks, the canonical file, npz / robomimic / JSON readers, quality."""

import base64
import hashlib
import io
import json

import h5py
import numpy as np
import pytest
from PIL import Image

from learning.data import quality
from learning.data.demonstrations import Demonstrations
from learning.data.errors import DataError
from learning.data.formats import build_demonstrations
from learning.data.frames import FrameFile, row_blocks
from learning.data.loading import demonstrations_from_episodes, load_demonstrations, save_canonical
from learning.data.npz import read_frame

RNG = np.random.default_rng(0)


def _frames(t=20, h=8, w=6, c=3) -> np.ndarray:
    return RNG.integers(0, 256, (t, h, w, c), dtype=np.uint8)


def _demos(state_dim=2, t=20, **images) -> Demonstrations:
    images = images or {"top": _frames(t)}
    return build_demonstrations(RNG.normal(size=(t, state_dim)), RNG.normal(size=(t, 2)),
                                episode_ids=np.repeat([0, 1], t // 2), images=images)  # fmt: skip


def _b64(frame: np.ndarray) -> str:
    out = io.BytesIO()
    Image.fromarray(frame).save(out, format="PNG")
    return base64.b64encode(out.getvalue()).decode()


class TestChecks:
    @pytest.mark.parametrize(
        ("frames", "fragment"),
        [(_frames().astype(np.float32), "uint8"), (_frames(c=2), "C 1 (grey) or 3"),
         (_frames(t=19), "19 frames"), (_frames()[..., 0], "(T, H, W, C)")],
    )  # fmt: skip
    def test_bad_frames_name_the_array(self, frames, fragment):
        with pytest.raises(DataError, match="images_top") as caught:
            _demos(top=frames)
        assert fragment in str(caught.value)

    def test_bad_camera_name(self):
        with pytest.raises(DataError, match="camera name"):
            _demos(**{"_top": _frames()})

    def test_state_may_be_empty_only_with_cameras(self):
        assert _demos(state_dim=0).observation_dim == 0
        with pytest.raises(DataError, match="0 only with cameras"):
            build_demonstrations(np.zeros((5, 0)))

    def test_image_shapes(self):
        demos = _demos(top=_frames(), grey=_frames(c=1, h=4, w=4))
        assert demos.image_shapes == {"top": (8, 6, 3), "grey": (4, 4, 1)}
        assert build_demonstrations(np.ones((3, 1))).image_shapes == {}


class TestCanonical:
    def test_round_trip_exact_and_deterministic(self, tmp_path):
        demos = _demos(state_dim=0, top=_frames(), grey=_frames(c=1))
        save_canonical(demos, tmp_path / "a.npz")
        back, fmt = load_demonstrations(tmp_path / "a.npz")
        assert fmt == "npz" and back.observation_dim == 0
        for cam, frames in demos.images.items():
            np.testing.assert_array_equal(back.images[cam], frames)
            assert back.images[cam].dtype == np.uint8 and not back.images[cam].flags.writeable  # mapped
        np.testing.assert_array_equal(back.actions, demos.actions)
        save_canonical(back, tmp_path / "b.npz")  # again from the mapped arrays
        digest = [hashlib.sha256((tmp_path / n).read_bytes()).hexdigest() for n in ("a.npz", "b.npz")]
        assert digest[0] == digest[1]
        with np.load(tmp_path / "a.npz") as z:  # plain numpy reads it too
            np.testing.assert_array_equal(z["images_top"], demos.images["top"])

    def test_read_frame(self, tmp_path):
        demos = _demos()
        save_canonical(demos, tmp_path / "a.npz")
        np.testing.assert_array_equal(read_frame(tmp_path / "a.npz", "top", 13), demos.images["top"][13])
        with pytest.raises(KeyError):
            read_frame(tmp_path / "a.npz", "side", 0)
        with pytest.raises(IndexError):
            read_frame(tmp_path / "a.npz", "top", 20)

    def test_row_blocks_cover_the_array(self, tmp_path):
        demos = _demos(t=4000, top=_frames(t=4000, h=32, w=32))
        save_canonical(demos, tmp_path / "a.npz")
        mapped = load_demonstrations(tmp_path / "a.npz")[0].images["top"]
        blocks = list(row_blocks(mapped))
        assert len(blocks) > 1
        np.testing.assert_array_equal(np.concatenate(blocks), demos.images["top"])


class TestReaders:
    def test_npz_compressed_images_are_staged_and_leave_nothing(self, tmp_path):
        frames = _frames()
        np.savez_compressed(tmp_path / "d.npz", observations=np.ones((20, 1)), images_wrist=frames)
        demos, _ = load_demonstrations(tmp_path / "d.npz")
        np.testing.assert_array_equal(demos.images["wrist"], frames)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["d.npz"]

    def test_npz_images_must_be_uint8(self, tmp_path):
        np.savez(tmp_path / "d.npz", observations=np.ones((20, 1)), images_top=_frames().astype(np.int16))
        with pytest.raises(DataError, match=r"images_top.*uint8"):
            load_demonstrations(tmp_path / "d.npz")

    def test_robomimic_cameras_and_sorted_state(self, tmp_path):
        frames = _frames(t=10)
        with h5py.File(tmp_path / "r.hdf5", "w") as f:
            for i in range(2):
                g = f.create_group(f"data/demo_{i}")
                g["actions"] = np.ones((5, 2))
                g["obs/top_image"] = frames[5 * i : 5 * i + 5]
                g["obs/z"] = np.full((5, 1), 3.0)
                g["obs/a"] = np.full((5, 2), 1.0)
                g["next_obs/top_image"] = frames[5 * i : 5 * i + 5]
                g["next_obs/z"] = np.full((5, 1), 4.0)
                g["next_obs/a"] = np.full((5, 2), 2.0)
        demos, fmt = load_demonstrations(tmp_path / "r.hdf5")
        assert fmt == "robomimic" and demos.image_shapes == {"top": (8, 6, 3)}
        np.testing.assert_array_equal(demos.observations[0], [1.0, 1.0, 3.0])  # a then z
        np.testing.assert_array_equal(demos.next_observations[0], [2.0, 2.0, 4.0])
        np.testing.assert_array_equal(demos.images["top"], frames)

    def test_robomimic_camera_keeps_its_size(self, tmp_path):
        with h5py.File(tmp_path / "r.hdf5", "w") as f:
            for i, size in enumerate((8, 9)):
                g = f.create_group(f"data/demo_{i}")
                g["actions"] = np.ones((3, 2))
                g["obs/top_image"] = np.zeros((3, size, size, 3), np.uint8)
        with pytest.raises(DataError, match=r"data/demo_1/obs/top_image.*keeps one size"):
            load_demonstrations(tmp_path / "r.hdf5")

    def test_json_frames(self, tmp_path):
        frames = _frames(t=5, c=1)
        episode = {"actions": [[0.0]] * 5, "images": {"grey": [_b64(f[:, :, 0]) for f in frames]}}
        demos = demonstrations_from_episodes([episode])
        assert demos.observations.shape == (5, 0)
        np.testing.assert_array_equal(demos.images["grey"], frames)
        (tmp_path / "d.jsonl").write_text(json.dumps(episode) + "\n")
        np.testing.assert_array_equal(load_demonstrations(tmp_path / "d.jsonl")[0].images["grey"], frames)

    @pytest.mark.parametrize(
        ("images", "fragment"),
        [({"top": ["AAAA"] * 2}, "episodes[0] images.top step 0"), ({"top": ["@@"] * 2}, "not valid base64"),
         ({"top": [_b64(np.zeros((4, 4, 3), np.uint8))]}, "is 1 frames; expected 2")],
    )  # fmt: skip
    def test_json_bad_frames(self, images, fragment):
        with pytest.raises(DataError) as caught:
            demonstrations_from_episodes([{"observations": [[0.0]] * 2, "images": images}])
        assert fragment in str(caught.value)

    def test_json_cameras_must_match_between_episodes(self):
        frame = _b64(np.zeros((4, 4, 3), np.uint8))
        episodes = [{"observations": [[0.0]], "images": {"top": [frame]}},
                    {"observations": [[0.0]], "images": {"side": [frame]}}]  # fmt: skip
        with pytest.raises(DataError, match=r"episodes\[1\].*camera images\.side"):
            demonstrations_from_episodes(episodes)


def test_frame_file_leaves_nothing_on_error(tmp_path):
    staged = FrameFile(tmp_path, "images_top", (3, 2, 2, 1))
    with pytest.raises(DataError, match="no frame for row 1"), staged as f:
        f.write(0, np.zeros((2, 2, 1), np.uint8))
        f.write(2, np.zeros((2, 2, 1), np.uint8))
        f.finish()
    assert list(tmp_path.iterdir()) == []


def test_quality_describes_cameras_and_skips_state_checks_without_state():
    demos = _demos(state_dim=0)
    described = quality.describe(demos)
    assert described["images"] == {"top": [8, 6, 3]} and described["observation_dim"] == 0
    found = quality.warnings(demos)
    assert not any("never change" in w or "repeat an earlier" in w for w in found)
