"""The datasets resource over HTTP: every format, the numbers, warnings, rejections."""

import io
import json

import h5py
import numpy as np
import pytest

from app.db.models import Dataset, Policy, PolicyVersion
from tests.helpers import assert_problem


def npz_bytes(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def discrete_arrays(episodes=12, length=20, seed=0):
    rng = np.random.default_rng(seed)
    t = episodes * length
    return {
        "observations": rng.normal(size=(t, 4)).astype(np.float32),
        "actions": rng.integers(0, 2, size=t),
        "rewards": rng.normal(size=t).astype(np.float32),
        "episode_ids": np.repeat(np.arange(episodes), length),
    }


def upload(client, content: bytes, name="demos", filename="demos.npz", **fields):
    return client.post(
        "/v1/datasets", files={"file": (filename, content)}, data={"name": name, **fields}
    )


def assert_nothing_stored(client):
    app = client.app
    with app.state.sessionmaker() as session:
        assert session.query(Dataset).count() == 0
    store = app.state.store
    assert store.total_bytes() == 0
    assert list(store.tmp_dir.iterdir()) == []


class TestUploadFormats:
    def test_npz_discrete_numbers_match_numpy(self, client):
        arrays = discrete_arrays()
        r = upload(client, npz_bytes(**arrays))
        assert r.status_code == 201, r.text
        body = r.json()
        returns = np.bincount(arrays["episode_ids"], weights=arrays["rewards"].astype(np.float64))
        assert body["format"] == "npz"
        assert body["num_episodes"] == 12 and body["num_transitions"] == 240
        assert body["observation_dim"] == 4
        assert body["action"]["type"] == "discrete" and body["action"]["num_actions"] == 2
        for key, fn in {"mean": np.mean, "std": np.std, "min": np.min, "max": np.max}.items():
            assert body["episode_return"][key] == pytest.approx(fn(returns), rel=1e-5)
        assert len(body["sha256"]) == 64 and body["size_bytes"] == len(npz_bytes(**arrays))

    def test_npz_continuous_takes_env_bounds(self, client):
        rng = np.random.default_rng(1)
        obs = rng.normal(size=(600, 3)).astype(np.float32)
        actions = rng.uniform(-1, 1, size=(600, 1)).astype(np.float32)
        starts = np.zeros(600, bool)
        starts[::200] = True
        r = upload(client, npz_bytes(observations=obs, actions=actions, episode_starts=starts),
                   env_id="Pendulum-v1")
        assert r.status_code == 201, r.text
        body = r.json()
        assert body["env_id"] == "Pendulum-v1" and body["num_episodes"] == 3
        assert body["action"] == {"type": "continuous", "dim": 1, "num_actions": None,
                                  "low": [-2.0], "high": [2.0]}

    def test_observation_only_dataset(self, client):
        obs = np.random.default_rng(2).normal(size=(50, 4)).astype(np.float32)
        body = upload(client, npz_bytes(observations=obs)).json()
        assert body["action"]["type"] == "none"
        assert any("observation-only" in w for w in body["warnings"])

    def test_minari_hdf5_round_trip(self, client, tmp_path):
        path = tmp_path / "m.hdf5"
        rng = np.random.default_rng(3)
        with h5py.File(path, "w") as f:
            for i in range(3):
                g = f.create_group(f"episode_{i}")
                g["observations"] = rng.normal(size=(11, 4))
                g["actions"] = rng.normal(size=(10, 2)).astype(np.float32)
                g["rewards"] = np.ones(10)
                g["terminations"] = np.r_[np.zeros(9, bool), True]
                g["truncations"] = np.zeros(10, bool)
        content = path.read_bytes()
        body = upload(client, content, filename="whatever.bin").json()
        assert body["format"] == "minari"
        assert (body["num_episodes"], body["num_transitions"]) == (3, 30)
        assert body["episode_return"]["mean"] == pytest.approx(10.0)
        assert client.get(f"/v1/datasets/{body['id']}/download").content == content

    def test_robomimic_hdf5(self, client, tmp_path):
        path = tmp_path / "r.hdf5"
        rng = np.random.default_rng(4)
        with h5py.File(path, "w") as f:
            for i in range(2):
                g = f.create_group(f"data/demo_{i}")
                g["obs/joint"] = rng.normal(size=(15, 7))
                g["obs/eef"] = rng.normal(size=(15, 3))
                g["actions"] = rng.normal(size=(15, 7))
        body = upload(client, path.read_bytes()).json()
        assert body["format"] == "robomimic"
        assert body["observation_dim"] == 10 and body["action"]["dim"] == 7

    def test_jsonl_round_trip(self, client):
        lines = [
            {"observations": [[0.0, 1.0], [1.0, 2.0]], "actions": [0, 1], "rewards": [1.0, 0.5]},
            {"observations": [[2.0, 3.0]], "actions": [1], "rewards": [2.0]},
        ]
        content = "\n".join(json.dumps(x) for x in lines).encode()
        body = upload(client, content, filename="d.npz").json()  # name lies: content decides
        assert body["format"] == "jsonl"
        assert body["episode_return"]["max"] == 2.0
        assert client.get(f"/v1/datasets/{body['id']}/download").content == content

    def test_npz_named_jsonl_is_npz(self, client):
        content = npz_bytes(**discrete_arrays())
        r = upload(client, content, filename="data.jsonl")
        assert r.json()["format"] == "npz"
        download = client.get(f"/v1/datasets/{r.json()['id']}/download")
        assert download.content == content
        with np.load(io.BytesIO(download.content), allow_pickle=False) as back:
            np.testing.assert_array_equal(back["actions"], discrete_arrays()["actions"])

    def test_json_body(self, client):
        episodes = [{"observations": [[0.0, 1.0], [1.0, 1.0]], "actions": [[0.5], [0.25]]}]
        r = client.post("/v1/datasets", json={"name": "tiny", "episodes": episodes})
        assert r.status_code == 201, r.text
        assert r.json()["action"]["type"] == "continuous"
        line = client.get(f"/v1/datasets/{r.json()['id']}/download").text.strip()
        assert json.loads(line) == episodes[0]

    def test_goal_dims(self, client):
        body = upload(client, npz_bytes(**discrete_arrays()), goal_dims="2,3").json()
        assert body["goal_dims"] == [2, 3]


class TestWarnings:
    def test_few_demos_constant_features_duplicates(self, client):
        arrays = discrete_arrays(episodes=2, length=10)
        arrays["observations"][:, 1] = 7.0
        arrays["observations"][5] = arrays["observations"][4]
        arrays["actions"][5] = arrays["actions"][4]
        body = upload(client, npz_bytes(**arrays), env_id="CartPole-v1").json()
        text = " | ".join(body["warnings"])
        assert "2 demonstration" in text and "10-50" in text
        assert "never change (indices 1)" in text
        assert "duplicate" in text

    def test_same_content_shares_the_artifact(self, client):
        content = npz_bytes(**discrete_arrays())
        first = upload(client, content, name="a").json()
        second = upload(client, content, name="b").json()
        assert first["sha256"] == second["sha256"] and first["id"] != second["id"]
        assert any(first["id"] in w for w in second["warnings"])
        store = client.app.state.store
        assert len(list(store.root.glob("??/??/*"))) == 2  # one upload + one canonical array file


class TestRejections:
    @pytest.mark.parametrize(
        ("content", "fragment"),
        [
            (b"\x00\x01garbage that is no known format", "format"),
            (npz_bytes(**discrete_arrays())[:300], "file"),
            (npz_bytes(observations=np.zeros((0, 4), np.float32), actions=np.zeros(0, int)), "empty"),
            (npz_bytes(observations=np.zeros((5, 4), np.float32), actions=np.zeros(4, int)), "actions"),
            (npz_bytes(observations=np.array([[np.nan, 0.0]] * 3, np.float32)), "observations"),
            (npz_bytes(observations=np.array([[1.0, np.inf]] * 3)), "observations"),
            (npz_bytes(observations=np.array([["a", "b"]] * 3)), "observations"),
            (b'{"observations": [[0, 1], [1]], "actions": [0, 1]}', "observations"),
            (b'{"observations": [[0, 1]]}\n{"observations": [[0, 1, 2]]}\n', "line 2"),
            (b'{"observations": [[0, 1]]}\n{not json}\n', "line 2"),
        ],
        ids=["unknown", "truncated", "empty", "lengths", "nan", "inf", "strings", "ragged",
             "ragged-episodes", "bad-line"],
    )
    def test_rejected_and_nothing_left(self, client, content, fragment):
        assert_problem(upload(client, content), 422, fragment)
        assert_nothing_stored(client)

    def test_pickled_objects_never_unpickled(self, client, tmp_path):
        marker = tmp_path / "pwned"

        class Boom:
            def __reduce__(self):
                return (open, (str(marker), "w"))

        buf = io.BytesIO()
        np.savez(buf, observations=np.zeros((3, 2), np.float32),
                 actions=np.array([Boom(), 1, 2], dtype=object))
        assert_problem(upload(client, buf.getvalue()), 422, "actions")
        assert not marker.exists()
        assert_nothing_stored(client)

    def test_env_mismatch(self, client):
        r = upload(client, npz_bytes(**discrete_arrays()), env_id="Pendulum-v1")
        assert_problem(r, 422, "Pendulum-v1 observations have 3")
        assert_nothing_stored(client)

    def test_unknown_env(self, client):
        assert_problem(upload(client, npz_bytes(**discrete_arrays()), env_id="Nope-v9"), 422, "env_id")

    def test_gymnasium_env_bcserve_does_not_support_is_refused_at_upload(self, client):
        # FrozenLake-v1 is a real Gymnasium id, but no algorithm here could use the dataset
        r = upload(client, npz_bytes(**discrete_arrays()), env_id="FrozenLake-v1")
        assert_problem(r, 422, "unsupported environment 'FrozenLake-v1'")
        assert_nothing_stored(client)

    @pytest.mark.parametrize("goal_dims", ["9", "1,1", "x", "0,1,2,3"])
    def test_bad_goal_dims(self, client, goal_dims):
        assert_problem(upload(client, npz_bytes(**discrete_arrays()), goal_dims=goal_dims), 422,
                       "goal_dims")
        assert_nothing_stored(client)

    def test_missing_name_and_file(self, client):
        r = client.post("/v1/datasets", files={"other": ("x", b"1")}, data={})
        body = assert_problem(r, 422, "file", "name")
        assert {tuple(e["loc"]) for e in body["errors"]} == {("body", "file"), ("body", "name")}
        assert_nothing_stored(client)

    def test_wrong_content_type(self, client):
        assert_problem(client.post("/v1/datasets", content=b"x",
                                   headers={"Content-Type": "text/plain"}), 415)

    def test_bad_json_body(self, client):
        r = client.post("/v1/datasets", content=b"{oops", headers={"Content-Type": "application/json"})
        assert_problem(r, 422)
        r = client.post("/v1/datasets", json={"name": "x", "episodes": []})
        assert_problem(r, 422, "episodes")


class TestSizeLimit:
    @pytest.fixture
    def small(self, app_factory):
        from fastapi.testclient import TestClient

        with TestClient(app_factory(max_upload_mb=0.01)) as c:
            yield c

    def test_declared_length_over_limit(self, small):
        assert_problem(upload(small, b"x" * 20_000), 413, "limit")
        assert_nothing_stored(small)

    def test_streamed_body_over_limit(self, small):
        body = b"--b\r\nContent-Disposition: form-data; name=\"file\"; filename=\"f\"\r\n\r\n"

        def chunks():
            yield body
            for _ in range(100):
                yield b"y" * 1000

        r = small.post("/v1/datasets", content=chunks(),
                       headers={"Content-Type": "multipart/form-data; boundary=b"})
        assert_problem(r, 413)
        assert_nothing_stored(small)


class TestListGetDelete:
    def test_list_with_limit_offset(self, client):
        ids = [upload(client, npz_bytes(**discrete_arrays(seed=i)), name=f"d{i}").json()["id"]
               for i in range(3)]
        page = client.get("/v1/datasets?limit=2&offset=0").json()
        assert page["count"] == 3 and len(page["data"]) == 2
        rest = client.get("/v1/datasets?limit=2&offset=2").json()["data"]
        assert {d["id"] for d in page["data"] + rest} == set(ids)

    def test_get_and_404(self, client):
        created = upload(client, npz_bytes(**discrete_arrays())).json()
        assert client.get(f"/v1/datasets/{created['id']}").json() == created
        assert_problem(client.get("/v1/datasets/nope"), 404, "nope")
        assert_problem(client.get("/v1/datasets/nope/download"), 404)

    def test_delete_removes_files(self, client):
        created = upload(client, npz_bytes(**discrete_arrays())).json()
        body = client.delete(f"/v1/datasets/{created['id']}").json()
        assert body["deleted"] and not body["artifact_kept"]
        assert_problem(client.get(f"/v1/datasets/{created['id']}"), 404)
        assert_nothing_stored(client)

    def test_delete_keeps_files_a_version_was_trained_on(self, client):
        created = upload(client, npz_bytes(**discrete_arrays())).json()
        with client.app.state.sessionmaker.begin() as session:
            session.add(Policy(name="p"))
            session.flush()
            session.add(PolicyVersion(
                policy_name="p", version=1, dataset_id=created["id"], algorithm="bc", config={},
                observation_dim=4, action={}, weights_sha256="0" * 64, config_sha256="0" * 64,
            ))
        body = client.delete(f"/v1/datasets/{created['id']}").json()
        assert body["artifact_kept"] and "policy version" in body["detail"]
        assert client.app.state.store.exists(created["sha256"])


def test_delete_keeps_files_a_queued_training_job_needs(client):
    from app.db.models import Job

    created = upload(client, npz_bytes(**discrete_arrays())).json()
    with client.app.state.sessionmaker.begin() as session:
        session.add(Job(kind="train", status="queued", params={"dataset_id": created["id"]}))
    body = client.delete(f"/v1/datasets/{created['id']}").json()
    assert body["artifact_kept"] and "1 training job" in body["detail"]
    assert client.app.state.store.exists(created["sha256"])


def test_deleting_a_collected_dataset_removes_its_one_file(client):
    """A collection stores its canonical arrays as the dataset's file too (one sha)."""
    from app.services import datasets as service

    demos, _ = service.parse_upload(_staged_upload(client, npz_bytes(**discrete_arrays())))
    store = client.app.state.store
    sha, size = service.store_arrays(store, demos)
    with client.app.state.sessionmaker.begin() as session:
        row = service.add_dataset(
            session=session, demos=demos, name="collected", env_id=None, fmt="npz", goal_dims=[],
            sha256=sha, size_bytes=size, arrays_sha256=sha, twin=None,
        )
    body = client.delete(f"/v1/datasets/{row.id}").json()
    assert body["detail"] == "dataset and its files deleted" and not body["artifact_kept"]
    assert not store.exists(sha)


def _staged_upload(client, content: bytes):
    from app.services import datasets as service

    staged = client.app.state.store.temp_file()
    staged.write_bytes(content)
    return service.Upload(staged, "0" * 64, len(content), "staged", None, None)


def test_a_twin_committed_after_its_twin_was_deleted_stores_the_files_again(client):
    """The race of an upload with the deletion of a dataset of the same content, in the
    order that lost files: the upload deduplicates onto the stored files, the deletion sees
    no twin row and removes them, then the upload commits. Its check after the commit
    (``restore_removed``, what the route and the collect job run) stores them again."""
    from app.services import datasets as service

    content = npz_bytes(**discrete_arrays())
    first = upload(client, content).json()
    store = client.app.state.store
    staged = store.temp_file()
    staged.write_bytes(content)
    twin = service.Upload(staged, first["sha256"], len(content), "twin", None, None)
    demos, fmt = service.parse_upload(twin)
    arrays_sha, _ = service.store_arrays(store, demos)
    store.put_file(staged, twin.sha256, keep=True)
    with client.app.state.sessionmaker() as session:  # both deduplicated onto the first's files
        assert arrays_sha == service.get_dataset(session, first["id"]).arrays_sha256

    assert client.delete(f"/v1/datasets/{first['id']}").json()["detail"] == "dataset and its files deleted"
    assert not store.exists(first["sha256"]) and not store.exists(arrays_sha)
    with client.app.state.sessionmaker.begin() as session:
        row = service.add_dataset(
            session=session, demos=demos, name="twin", env_id=None, fmt=fmt, goal_dims=[],
            sha256=twin.sha256, size_bytes=twin.size, arrays_sha256=arrays_sha, twin=None,
        )
    service.restore_removed(store, demos, arrays_sha, twin)
    staged.unlink()
    assert client.get(f"/v1/datasets/{row.id}/download").content == content
    assert service.load_demonstrations(store, row).observations.shape == demos.observations.shape


def test_upload_stores_its_artifacts_without_waiting_for_the_sqlite_write_lock(tmp_path):
    """SQLite has one write lock: an upload waits for it only to insert its row, never while
    it stores its artifacts (32 clients uploading at once timed out on the lock when it did)."""
    import threading
    import time

    from fastapi.testclient import TestClient

    from app.config import Settings
    from app.db.session import make_engine
    from app.main import create_app
    from tests.conftest import make_database

    url, _ = make_database("sqlite", tmp_path)
    app = create_app(Settings(data_dir=tmp_path / "var", database_url=url,
                              broker_url=f"sqla+sqlite:///{tmp_path / 'broker.db'}"))
    locker = make_engine(url)
    answers: list = []
    with TestClient(app) as client, locker.connect() as conn:
        conn.begin()  # BEGIN IMMEDIATE: another writer holds the lock
        content = npz_bytes(**discrete_arrays())
        sending = threading.Thread(target=lambda: answers.append(upload(client, content)))
        sending.start()
        try:
            deadline = time.monotonic() + 20  # under the 30 s busy timeout
            stored = lambda: list(app.state.store.artifacts_older_than(time.time() + 60))  # noqa: E731
            while len(stored()) < 2:  # the upload's bytes and its canonical arrays
                assert time.monotonic() < deadline, "the upload did not store its artifacts while locked out"
                time.sleep(0.05)
            time.sleep(0.2)
            assert sending.is_alive() and not answers  # its row waits for the lock
        finally:
            conn.rollback()
            sending.join(40)
    locker.dispose()
    assert answers[0].status_code == 201, answers[0].text
    with app.state.read_sessionmaker() as session:
        assert session.query(Dataset).count() == 1
