"""Datasets with cameras over HTTP: LeRobot archives, robomimic, npz and JSON frames; the
frames endpoint; bad uploads answered 4xx with nothing left behind."""

import base64
import io
import json
import tarfile

import h5py
import numpy as np
import pytest
from PIL import Image

from app.services.datasets import load_demonstrations
from tests.app.test_datasets import assert_nothing_stored, upload
from tests.helpers import assert_problem
from tests.lerobot_fixtures import archive, lerobot_archive, write_lerobot

pytestmark = pytest.mark.timeout(120)


def _png(frame: np.ndarray) -> str:
    out = io.BytesIO()
    Image.fromarray(frame).save(out, format="PNG")
    return base64.b64encode(out.getvalue()).decode()


def _stored(client, body):
    with client.app.state.sessionmaker() as session:
        from app.services.datasets import get_dataset

        return load_demonstrations(client.app.state.store, get_dataset(session, body["id"]))


class TestLeRobotUpload:
    @pytest.mark.parametrize(
        ("version", "kind", "codec"),
        [("v3.0", "tar.gz", "libsvtav1"), ("v2.1", "zip", "libx264"), ("v3.0", "tar", "libx264")],
    )
    def test_archive_answers_201_with_images(self, client, tmp_path, version, kind, codec):
        path, data = lerobot_archive(tmp_path, kind, version=version, codec=codec, length=[6, 9, 7])
        r = upload(client, path.read_bytes(), filename=f"set.{kind}")
        assert r.status_code == 201, r.text
        body = r.json()
        assert body["format"] == "lerobot"
        assert body["images"] == {"top": [64, 64, 3]}
        assert body["observation_dim"] == 6 and body["num_episodes"] == 3 and body["num_transitions"] == 22
        assert body["action"]["type"] == "continuous" and body["action"]["dim"] == 2
        demos = _stored(client, body)
        assert demos.images["top"].dtype == np.uint8
        levels = demos.images["top"][:, 32:, 32:, 0].mean(axis=(1, 2))
        assert np.abs(levels - data.levels).max() < 6  # each row got its own frame
        assert np.array_equal(demos.actions, data.actions)
        assert list(client.app.state.store.tmp_dir.iterdir()) == []
        download = client.get(f"/v1/datasets/{body['id']}/download")
        assert download.status_code == 200 and download.content == path.read_bytes()

    def test_camera_only_dataset_has_observation_dim_0(self, client, tmp_path):
        path, _ = lerobot_archive(tmp_path, state_dim=0, codec="libx264", cameras={"side": (32, 32, 3)})
        body = upload(client, path.read_bytes()).json()
        assert body["observation_dim"] == 0 and body["images"] == {"side": [32, 32, 3]}
        assert not any("never change" in w for w in body["warnings"])

    def test_frames_endpoint_gives_png(self, client, tmp_path):
        path, data = lerobot_archive(tmp_path, "tar", image_column=True, cameras={"top": (16, 20, 3)})
        body = upload(client, path.read_bytes()).json()
        r = client.get(f"/v1/datasets/{body['id']}/frames", params={"camera": "top", "index": 5})
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        assert np.array_equal(np.asarray(Image.open(io.BytesIO(r.content))), data.images["top"][5])
        assert_problem(client.get(f"/v1/datasets/{body['id']}/frames", params={"camera": "side", "index": 0}),
                       404, "side", "top")  # fmt: skip
        assert_problem(client.get(f"/v1/datasets/{body['id']}/frames", params={"camera": "top", "index": 36}),
                       422, "index 36", "0 to 35")  # fmt: skip

    def test_state_dataset_answers_no_images(self, client):
        obs = np.random.default_rng(0).normal(size=(40, 3))
        buf = io.BytesIO()
        np.savez(buf, observations=obs)
        body = upload(client, buf.getvalue()).json()
        assert body["images"] == {}
        r = client.get(f"/v1/datasets/{body['id']}/frames", params={"camera": "top", "index": 0})
        assert_problem(r, 404, "no cameras")


class TestPixelEnvCompatibility:
    def test_fits_reacher_pixels(self, client, tmp_path):
        path, _ = lerobot_archive(tmp_path, codec="libx264", episodes=2, length=5)
        body = upload(client, path.read_bytes(), env_id="bcserve/ReacherPixels-v0").json()
        assert body["env_id"] == "bcserve/ReacherPixels-v0" and body["images"] == {"top": [64, 64, 3]}
        assert body["action"]["low"] == [-1.0, -1.0]  # the env's box

    def test_fits_inverted_pendulum_pixels_without_state(self, client, tmp_path):
        path, _ = lerobot_archive(tmp_path, codec="libx264", state_dim=0, action_dim=1, episodes=2, length=5,
                                  cameras={"side": (64, 64, 3)})  # fmt: skip
        r = upload(client, path.read_bytes(), env_id="bcserve/InvertedPendulumPixels-v0")
        assert r.status_code == 201, r.text
        assert r.json()["observation_dim"] == 0

    @pytest.mark.parametrize(
        ("cameras", "fragment"), [({"top": (32, 32, 3)}, "images_top"), ({"side": (64, 64, 3)}, "side")]
    )
    def test_camera_mismatch_is_refused(self, client, tmp_path, cameras, fragment):
        path, _ = lerobot_archive(tmp_path, codec="libx264", episodes=1, length=4, cameras=cameras)
        assert_problem(upload(client, path.read_bytes(), env_id="bcserve/ReacherPixels-v0"), 422, fragment)
        assert_nothing_stored(client)


class TestOtherFormatsWithCameras:
    def test_robomimic_image_keys_are_cameras(self, client, tmp_path):
        rng = np.random.default_rng(1)
        frames = rng.integers(0, 256, (2, 10, 12, 12, 3), dtype=np.uint8)
        with h5py.File(tmp_path / "r.hdf5", "w") as f:
            for i in range(2):
                g = f.create_group(f"data/demo_{i}")
                g["actions"] = rng.normal(size=(10, 2))
                g["obs/agentview_image"] = frames[i]
                g["obs/joints"] = rng.normal(size=(10, 3))
                g["obs/gripper"] = rng.normal(size=(10, 1))
        body = upload(client, (tmp_path / "r.hdf5").read_bytes(), filename="r.hdf5").json()
        assert body["format"] == "robomimic"
        assert body["observation_dim"] == 4 and body["images"] == {"agentview": [12, 12, 3]}
        assert np.array_equal(_stored(client, body).images["agentview"], frames.reshape(20, 12, 12, 3))

    def test_npz_images(self, client):
        rng = np.random.default_rng(2)
        frames = rng.integers(0, 256, (30, 8, 8, 1), dtype=np.uint8)
        buf = io.BytesIO()
        np.savez_compressed(buf, observations=np.zeros((30, 0)), actions=rng.normal(size=(30, 2)),
                            images_wrist=frames)  # fmt: skip
        body = upload(client, buf.getvalue()).json()
        assert body["images"] == {"wrist": [8, 8, 1]} and body["observation_dim"] == 0
        assert np.array_equal(_stored(client, body).images["wrist"], frames)

    def test_json_episodes_with_base64_frames(self, client):
        rng = np.random.default_rng(3)
        frames = rng.integers(0, 256, (7, 8, 8, 3), dtype=np.uint8)
        episodes = [
            {"observations": [[0.0, 1.0]] * len(part), "actions": [[0.5]] * len(part),
             "images": {"top": [_png(f) for f in part]}}
            for part in (frames[:3], frames[3:])
        ]  # fmt: skip
        r = client.post("/v1/datasets", json={"name": "json", "episodes": episodes})
        assert r.status_code == 201, r.text
        assert r.json()["images"] == {"top": [8, 8, 3]}
        assert np.array_equal(_stored(client, r.json()).images["top"], frames)

    def test_json_bad_frame_names_episode_camera_and_step(self, client):
        frame = np.zeros((8, 8, 3), np.uint8)
        episodes = [{"observations": [[0.0]] * 2, "images": {"top": [_png(frame), "bm90IGFuIGltYWdl"]}}]
        r = client.post("/v1/datasets", json={"name": "json", "episodes": episodes})
        assert_problem(r, 422, "line 1 images.top step 1", "png or jpeg")  # the body is staged as JSON Lines
        assert_nothing_stored(client)


def _tar_with(tmp_path, name: str, *, kind: str = "file", data: bytes = b"x") -> bytes:
    root = tmp_path / "ok"
    write_lerobot(root, codec="libx264", episodes=1, length=4, cameras={"top": (16, 16, 3)})
    out = io.BytesIO()
    with tarfile.open(fileobj=out, mode="w:gz") as t:
        for p in sorted(root.rglob("*")):
            if p.is_file():
                t.add(p, p.relative_to(root).as_posix())
        member = tarfile.TarInfo(name)
        if kind == "symlink":
            member.type, member.linkname = tarfile.SYMTYPE, "/etc/passwd"
            t.addfile(member)
        elif kind == "device":
            member.type = tarfile.CHRTYPE
            t.addfile(member)
        else:
            member.size = len(data)
            t.addfile(member, io.BytesIO(data))
    return out.getvalue()


class TestLeRobotRejections:
    @pytest.mark.parametrize(
        ("name", "kind", "fragment"),
        [("../escape.txt", "file", "escapes"), ("/abs/path.txt", "file", "absolute"),
         ("meta/link", "symlink", "link"), ("dev", "device", "device")],
    )  # fmt: skip
    def test_unsafe_members(self, client, tmp_path, name, kind, fragment):
        assert_problem(upload(client, _tar_with(tmp_path, name, kind=kind)), 422, fragment)
        assert_nothing_stored(client)
        assert not (tmp_path.parent / "escape.txt").exists()

    def test_archive_bomb_is_413(self, app_factory, tmp_path):
        from fastapi.testclient import TestClient

        bomb = _tar_with(tmp_path, "zeros.bin", data=bytes(40 << 20))  # 40 MB of zeros: ~40 kB gzipped
        with TestClient(app_factory(max_upload_mb=1)) as small:
            assert_problem(upload(small, bomb), 413, "archive bomb")
            assert_nothing_stored(small)

    def test_missing_info_json(self, client, tmp_path):
        root = tmp_path / "r"
        write_lerobot(root, codec="libx264", episodes=1, length=4, cameras={"top": (16, 16, 3)})
        (root / "meta" / "info.json").unlink()
        packed = archive(root, tmp_path / "a.tar.gz").read_bytes()
        assert_problem(upload(client, packed), 422, "meta/info.json")
        assert_nothing_stored(client)

    def test_unsupported_version(self, client, tmp_path):
        root = tmp_path / "r"
        write_lerobot(root, codec="libx264", episodes=1, length=4, cameras={"top": (16, 16, 3)})
        info = json.loads((root / "meta" / "info.json").read_text())
        (root / "meta" / "info.json").write_text(json.dumps(info | {"codebase_version": "v1.6"}))
        packed = archive(root, tmp_path / "a.zip", "zip").read_bytes()
        assert_problem(upload(client, packed), 422, "v1.6", "v3.0")
        assert_nothing_stored(client)

    def test_truncated_video(self, client, tmp_path):
        root = tmp_path / "r"
        write_lerobot(root, codec="libx264", episodes=2, length=6, cameras={"top": (16, 16, 3)})
        video = next((root / "videos").rglob("*.mp4"))
        video.write_bytes(video.read_bytes()[: video.stat().st_size // 2])
        assert_problem(upload(client, archive(root, tmp_path / "a.tar.gz").read_bytes()), 422, "mp4")
        assert_nothing_stored(client)


def test_sweep_removes_an_unpacked_tree_a_killed_upload_left(client):
    import time

    store = client.app.state.store
    left = store.tmp_dir / ".lerobot-killed" / "dataset" / "meta"
    left.mkdir(parents=True)
    (left / "info.json").write_text("{}")
    assert store.remove_temp_files_older_than(time.time() + 1) == 1
    assert list(store.tmp_dir.iterdir()) == []
