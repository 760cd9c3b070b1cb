"""The artifact stores: one set of behaviour tests run on the local directory and on S3.

No S3 service is reachable from the test machines, so a moto server on loopback stands
in for a real bucket: a separate HTTP server speaking the S3 REST API, which the store
reaches through boto3 over real sockets, exactly as it would reach AWS S3 or MinIO.
"""

import hashlib
import logging
import os
import socket
import threading
import time
import uuid

import pytest

from app.services.datasets import get_dataset, load_demonstrations
from app.storage import (
    ArtifactCorrupted,
    ArtifactNotFound,
    LocalArtifactStore,
    StoreUnavailable,
    open_store,
    shard,
)
from tests.app.test_datasets import discrete_arrays, npz_bytes, upload
from tests.faults import flip_byte
from tests.helpers import assert_problem

DATA = b"demonstrations " * 1000


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def s3_endpoint():
    """A moto S3 server on a free loopback port for the whole session."""
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one line per request otherwise
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    yield f"http://{host}:{port}"
    server.stop()


@pytest.fixture
def aws_env(monkeypatch, tmp_path):
    """Credentials through the standard AWS_* variables, and no user AWS config."""
    for name, value in {
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
        "AWS_CONFIG_FILE": str(tmp_path / "no-aws-config"),
        "AWS_SHARED_CREDENTIALS_FILE": str(tmp_path / "no-aws-credentials"),
        "AWS_EC2_METADATA_DISABLED": "true",
    }.items():
        monkeypatch.setenv(name, value)
    monkeypatch.delenv("AWS_PROFILE", raising=False)
    monkeypatch.delenv("AWS_SESSION_TOKEN", raising=False)


@pytest.fixture
def bucket(s3_endpoint, aws_env):
    """A fresh bucket, and a raw client to look at it behind the store's back."""
    import boto3

    name = f"bcserve-{uuid.uuid4().hex[:12]}"
    raw = boto3.client("s3", endpoint_url=s3_endpoint, region_name="us-east-1")
    raw.create_bucket(Bucket=name)
    return name, raw


def s3_url(endpoint: str, bucket: str, prefix: str = "artifacts", **params) -> str:
    query = "&".join(f"{k}={v}" for k, v in {"endpoint_url": endpoint, **params}.items())
    return f"s3://{bucket}/{prefix}?{query}"


@pytest.fixture(params=["local", "s3"])
def store(request, tmp_path):
    if request.param == "local":
        return open_store(f"file://{tmp_path / 'artifacts'}")
    name, _ = request.getfixturevalue("bucket")
    endpoint = request.getfixturevalue("s3_endpoint")
    return open_store(s3_url(endpoint, name, region="us-east-1"), data_dir=tmp_path / "var")


@pytest.fixture
def s3_store(bucket, s3_endpoint, tmp_path):
    return open_store(s3_url(s3_endpoint, bucket[0]), data_dir=tmp_path / "var")


def object_keys(bucket) -> list[str]:
    name, raw = bucket
    return [o["Key"] for o in raw.list_objects_v2(Bucket=name).get("Contents", [])]


# --- the same behaviour on both stores ---------------------------------------------------


class TestBothStores:
    def test_put_get_round_trip(self, store):
        digest = store.put_bytes(DATA)
        assert digest == sha(DATA)
        assert store.exists(digest)
        assert store.read_bytes(digest) == DATA
        with store.open(digest) as f:
            assert f.read() == DATA
        assert store.local_path(digest).read_bytes() == DATA
        assert store.total_bytes() == len(DATA)
        assert list(store.tmp_dir.iterdir()) == []

    def test_put_file_moves_the_staged_file(self, store):
        staged = store.temp_file()
        staged.write_bytes(DATA)
        assert store.put_file(staged) == sha(DATA)
        assert not staged.exists()
        assert store.put_chunks(iter([b"a" * 10, b"b" * 5])) == (sha(b"a" * 10 + b"b" * 5), 15)

    def test_same_content_is_stored_once(self, store):
        first = store.put_bytes(DATA)
        staged = store.temp_file()
        staged.write_bytes(DATA)
        assert store.put_file(staged, first) == first
        assert not staged.exists()
        assert store.put_chunks([DATA[:7], DATA[7:]]) == (first, len(DATA))
        assert store.total_bytes() == len(DATA)

    def test_failed_put_chunks_leaves_no_object_and_no_temp_file(self, store):
        def chunks():
            yield DATA
            raise ConnectionResetError("client went away")

        with pytest.raises(ConnectionResetError):
            store.put_chunks(chunks())
        assert not store.exists(sha(DATA))
        assert store.total_bytes() == 0
        assert list(store.tmp_dir.iterdir()) == []

    def test_delete(self, store):
        digest = store.put_bytes(DATA)
        store.local_path(digest)
        store.delete(digest)
        assert not store.exists(digest)
        with pytest.raises(ArtifactNotFound):
            store.read_bytes(digest)
        with pytest.raises(ArtifactNotFound):
            store.local_path(digest)
        store.delete(digest)  # deleting what is gone is not an error
        assert store.total_bytes() == 0

    def test_put_file_can_keep_the_staged_file(self, store):
        for _ in range(2):  # stored, then deduplicated
            staged = store.temp_file()
            staged.write_bytes(DATA)
            assert store.put_file(staged, keep=True) == sha(DATA)
            assert staged.read_bytes() == DATA
            staged.unlink()
        assert store.read_bytes(sha(DATA)) == DATA

    def test_remove_unless_needed(self, store):
        digest = store.put_bytes(DATA)
        assert not store.remove_unless(digest, lambda: True)
        assert store.read_bytes(digest) == DATA
        assert store.remove_unless(digest, lambda: False)
        assert not store.exists(digest)
        assert not store.remove_unless(digest, lambda: False)  # nothing to remove
        assert store.total_bytes() == 0

    def test_bytes_stored_again_while_a_removal_asks_are_kept(self, store):
        """While ``needed`` runs the artifact is out of reach: an upload of the same bytes
        stores them anew, and the set-aside copy put back over them holds the same bytes."""
        digest = store.put_bytes(DATA)

        def needed() -> bool:
            assert not store.exists(digest)
            assert store.put_bytes(DATA) == digest
            return True  # that upload's row committed before the question

        assert not store.remove_unless(digest, needed)
        assert store.read_bytes(digest) == DATA

    def test_a_removal_killed_half_way_is_settled_by_the_sweep(self, store):
        kept, gone = store.put_bytes(b"kept"), store.put_bytes(b"gone")
        for digest in (kept, gone):
            assert store._set_aside(digest) is not None  # the process dies here
        assert not store.exists(kept) and not store.exists(gone)
        assert store.settle_set_aside(lambda s: True, before=time.time() - 60) == 0  # in progress
        assert store.settle_set_aside(lambda s: s == kept, before=time.time() + 1) == 2
        assert store.read_bytes(kept) == b"kept" and not store.exists(gone)
        assert store.settle_set_aside(lambda s: True, before=time.time() + 1) == 0

    def test_missing_and_malformed_names(self, store):
        assert not store.exists("0" * 64)
        for name in ("0" * 64, "../" + "0" * 61, "A" * 64, ""):
            with pytest.raises(ArtifactNotFound):
                store.read_bytes(name)
            with pytest.raises(ArtifactNotFound):
                store.local_path(name)

    def test_check(self, store):
        store.check()
        assert list(store.tmp_dir.iterdir()) == []

    def test_local_path_is_stable(self, store):
        digest = store.put_bytes(DATA)
        first = store.local_path(digest)
        assert first.is_file() and first.read_bytes() == DATA
        assert store.local_path(digest) == first

    def test_a_verified_file_is_hashed_again_only_when_it_changes(self, store):
        digest = store.put_bytes(DATA)
        path = store.local_path(digest)
        st = path.stat()
        flip_byte(path)  # other bytes, same size, same mtime: only hashing again could tell
        os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
        assert store.local_path(digest) == path  # a cached load: not hashed again
        os.utime(path)  # the file changed: hashed on its next load
        if isinstance(store, LocalArtifactStore):  # the stored file itself: quarantined, refused
            with pytest.raises(ArtifactCorrupted):
                store.local_path(digest)
            assert store.is_quarantined(digest) and not store.exists(digest)
            with pytest.raises(ArtifactCorrupted):
                store.read_bytes(digest)
        else:  # a bad cached copy: dropped, and fetched again from the intact object
            assert store.local_path(digest).read_bytes() == DATA
            assert store.read_bytes(digest) == DATA and store.quarantined() == []


# --- what only S3 has --------------------------------------------------------------------


class TestS3:
    def test_keys_are_prefix_and_sharded_sha(self, s3_store, bucket):
        digest = s3_store.put_bytes(DATA)
        assert object_keys(bucket) == [f"artifacts/{digest[:2]}/{digest[2:4]}/{digest}"]

    def test_existing_key_is_not_uploaded_again(self, s3_store, monkeypatch):
        digest = s3_store.put_bytes(DATA)
        client = s3_store._client()

        def no_upload(*args, **kwargs):
            raise AssertionError("uploaded an artifact that was already there")

        monkeypatch.setattr(client, "upload_file", no_upload)
        assert s3_store.put_bytes(DATA) == digest

    def test_local_path_downloads_once_into_the_cache(self, s3_store, bucket):
        digest = s3_store.put_bytes(DATA)
        path = s3_store.local_path(digest)
        assert path.is_relative_to(s3_store.cache_dir)
        name, raw = bucket
        raw.delete_object(Bucket=name, Key=s3_store.key(digest))  # behind the store's back
        assert s3_store.local_path(digest) == path and path.read_bytes() == DATA
        assert s3_store.read_bytes(digest) == DATA  # served from the cache too

    def test_concurrent_readers_never_see_a_partial_file(self, s3_store):
        data = bytes(range(256)) * 20_000  # 5 MB: several reads from the socket
        digest = s3_store.put_bytes(data)
        seen, errors = [], []

        def read():
            try:
                seen.append(s3_store.local_path(digest).read_bytes() == data)
            except Exception as exc:
                errors.append(exc)

        threads = [threading.Thread(target=read) for _ in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert errors == [] and seen == [True] * 6
        assert list((s3_store.cache_dir / "tmp").iterdir()) == []

    def test_cache_is_bounded_least_recently_used_first(self, s3_store):
        blobs = [bytes([i]) * 1000 for i in range(3)]
        digests = [s3_store.put_bytes(b) for b in blobs]
        s3_store.cache_max_bytes, s3_store.cache_grace_s = 2500, 0
        for digest in digests:
            s3_store.local_path(digest)
        cached = sorted(p.name for p in s3_store.cache_dir.glob("??/??/*"))
        assert cached == sorted(digests[1:])
        assert s3_store.local_path(digests[0]).read_bytes() == blobs[0]  # fetched again

    def test_corrupted_object_is_refused_and_not_cached(self, s3_store, bucket):
        digest = sha(DATA)
        name, raw = bucket
        raw.put_object(Bucket=name, Key=s3_store.key(digest), Body=b"something else")
        with pytest.raises(ArtifactCorrupted):
            s3_store.local_path(digest)
        with pytest.raises(ArtifactCorrupted):
            s3_store.read_bytes(digest)
        assert list(s3_store.cache_dir.glob("??/??/*")) == []
        assert list((s3_store.cache_dir / "tmp").iterdir()) == []

    def test_total_bytes_counts_only_its_own_objects(self, s3_store, bucket):
        name, raw = bucket
        raw.put_object(Bucket=name, Key="other/thing", Body=b"x" * 100)
        raw.put_object(Bucket=name, Key="artifacts/notes.txt", Body=b"x" * 100)
        s3_store.put_bytes(DATA)
        assert s3_store.total_bytes() == len(DATA)

    def test_unreachable_endpoint(self, aws_env, tmp_path):
        from botocore.exceptions import EndpointConnectionError

        store = open_store(
            f"s3://bucket/p?endpoint_url=http://127.0.0.1:{closed_port()}", data_dir=tmp_path
        )
        with pytest.raises(EndpointConnectionError, match=r"127\.0\.0\.1"):
            store.check()
        with pytest.raises(StoreUnavailable, match=r"127\.0\.0\.1") as refused:  # a 503 in the API
            store.put_bytes(DATA)
        assert isinstance(refused.value.__cause__, EndpointConnectionError)
        assert list(store.tmp_dir.iterdir()) == []  # the staged copy is cleaned up

    def test_missing_bucket_fails_the_check(self, s3_endpoint, aws_env, tmp_path):
        store = open_store(s3_url(s3_endpoint, "no-such-bucket-here"), data_dir=tmp_path)
        with pytest.raises(LookupError, match="no-such-bucket-here"):
            store.check()


class TestOpenStore:
    def test_paths_and_file_urls(self, tmp_path):
        assert isinstance(open_store(str(tmp_path / "a")), LocalArtifactStore)
        store = open_store(f"file://{tmp_path / 'b'}")
        assert isinstance(store, LocalArtifactStore) and store.root == tmp_path / "b"

    def test_s3_url(self, aws_env, tmp_path):
        from app.storage_s3 import S3ArtifactStore

        store = open_store(
            "s3://my-bucket/some/prefix/?endpoint_url=http://minio:9000&region=eu-west-1",
            data_dir=tmp_path,
        )
        assert isinstance(store, S3ArtifactStore)
        assert (store.bucket, store.prefix, store.endpoint_url, store.region) == (
            "my-bucket", "some/prefix", "http://minio:9000", "eu-west-1"
        )
        assert store.addressing_style == "path"
        assert store.key("ab" * 32) == "some/prefix/ab/ab/" + "ab" * 32
        assert store.tmp_dir == tmp_path / "tmp"
        assert open_store("s3://b", data_dir=tmp_path).key("ab" * 32) == "ab/ab/" + "ab" * 32

    @pytest.mark.parametrize("url, fragment", [
        ("gs://bucket/x", "s3://bucket/prefix"),
        ("s3://bucket/x?endpoint=http://h", "endpoint_url"),
        ("s3:///x", "bucket"),
        ("s3://b/x?addressing_style=odd", "addressing_style"),
    ])
    def test_bad_urls_name_the_setting(self, url, fragment, tmp_path):
        with pytest.raises(ValueError, match="BCSERVE_ARTIFACT_URL") as info:
            open_store(url, data_dir=tmp_path)
        assert fragment in str(info.value)


# --- the API on an S3 store --------------------------------------------------------------


class TestApiOnS3:
    @pytest.fixture
    def s3_app(self, app_factory, bucket, s3_endpoint, monkeypatch, tmp_path):
        def make(endpoint=s3_endpoint):
            # create_app opens the store with BCSERVE_DATA_DIR as its local data directory
            monkeypatch.setenv("BCSERVE_DATA_DIR", str(tmp_path / "var"))
            return app_factory(artifact_url=s3_url(endpoint, bucket[0], "bcserve"))

        return make

    def test_upload_download_and_readiness(self, s3_app, bucket):
        from fastapi.testclient import TestClient

        content = npz_bytes(**discrete_arrays())
        with TestClient(s3_app()) as client:
            assert client.get("/readyz").json()["checks"]["artifact_store"] == "ok"
            r = upload(client, content)
            assert r.status_code == 201, r.text
            created = r.json()
            assert created["sha256"] == sha(content)
            assert f"bcserve/{sha(content)[:2]}/{sha(content)[2:4]}/{sha(content)}" in object_keys(bucket)
            download = client.get(f"/v1/datasets/{created['id']}/download")
            assert download.status_code == 200 and download.content == content
            with client.app.state.sessionmaker() as session:  # what training jobs read
                demos = load_demonstrations(client.app.state.store, get_dataset(session, created["id"]))
            assert demos.num_transitions == created["num_transitions"]
            assert list(client.app.state.store.tmp_dir.iterdir()) == []
            assert not client.delete(f"/v1/datasets/{created['id']}").json()["artifact_kept"]
            assert object_keys(bucket) == []

    def test_failing_puts_are_a_503_and_nothing_is_stored(self, s3_app, bucket):
        from fastapi.testclient import TestClient

        name, raw = bucket
        with TestClient(s3_app(), raise_server_exceptions=False) as client:
            raw.delete_bucket(Bucket=name)  # every put now fails: NoSuchBucket
            r = upload(client, npz_bytes(**discrete_arrays()))
            assert_problem(r, 503, "artifact store is unavailable", "NoSuchBucket", "nothing was stored")
            assert client.get("/v1/datasets").json()["count"] == 0
            assert list(client.app.state.store.tmp_dir.iterdir()) == []
        raw.create_bucket(Bucket=name)  # for the fixture's next user

    def test_corrupted_object_is_a_500_and_quarantined(self, s3_app, bucket):
        from fastapi.testclient import TestClient

        name, raw = bucket
        content = npz_bytes(**discrete_arrays())
        with TestClient(s3_app(), raise_server_exceptions=False) as client:
            created = upload(client, content).json()
            key = f"bcserve/{shard(created['sha256'])}"
            raw.put_object(Bucket=name, Key=key, Body=content[:-1] + b"!")
            store = client.app.state.store
            (store.cache_dir / shard(created["sha256"])).unlink(missing_ok=True)
            for _ in range(2):
                r = client.get(f"/v1/datasets/{created['id']}/download")
                body = assert_problem(r, 500, created["sha256"], f"dataset {created['id']}")
                assert body["type"].endswith("/artifact-corrupted")
            assert key not in object_keys(bucket)
            assert f"bcserve/quarantine/{created['sha256']}" in object_keys(bucket)
            assert store.quarantined() == [created["sha256"]]

    def test_readyz_names_the_unreachable_store(self, s3_app):
        from fastapi.testclient import TestClient

        with TestClient(s3_app(endpoint=f"http://127.0.0.1:{closed_port()}")) as client:
            body = assert_problem(client.get("/readyz"), 503, "artifact_store unreachable")
        assert "database" not in body["detail"] and "broker" not in body["detail"]

