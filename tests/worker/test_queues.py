"""Named queues: each job kind's task lands on its queue; workers pick queues by name."""

import pytest
import redis

from app.cli.server import worker_command
from app.config import Settings
from app.queue import QUEUE_OF_KIND, make_celery, parse_queues, send_job
from tests.e2e.servers import private_redis


def test_each_kind_is_sent_to_its_queue_on_redis(tmp_path):
    # A private server: the e2e services' workers consume the shared one during the session.
    with private_redis(tmp_path) as server:
        client = redis.Redis.from_url(server.url)
        celery = make_celery(Settings(data_dir=tmp_path, broker_url=server.url))
        try:
            for kind in QUEUE_OF_KIND:
                send_job(celery, kind, f"job-{kind}")
            lengths = {queue: client.llen(queue) for queue in ("train", "evaluate", "collect")}
        finally:
            celery.close()
            client.close()
    assert lengths == {"train": 2, "evaluate": 1, "collect": 1}  # train and dagger share "train"


def test_worker_takes_the_queues_it_is_given():
    assert worker_command(1)[-3] == "train,evaluate,collect"
    assert worker_command(2, "evaluate, train")[-3] == "evaluate,train"


@pytest.mark.parametrize("text", ["", "train,gpu", " , "])
def test_unknown_queues_are_refused(text):
    with pytest.raises(ValueError, match="--queues"):
        parse_queues(text)


DECLARE_QUEUES = """
import sys, time
from pathlib import Path
from app.config import Settings
from app.queue import make_celery
celery = make_celery(Settings(broker_url=sys.argv[1]))
go = Path(sys.argv[2])
Path(sys.argv[3]).touch()  # at the start line
deadline = time.monotonic() + 60
while not go.exists() and time.monotonic() < deadline:
    time.sleep(0.001)
with celery.connection_for_write() as connection:
    for i in range(30):
        connection.default_channel.queue_declare(f"q{i}")
"""


def test_processes_creating_the_embedded_brokers_queues_at_once_all_succeed(tmp_path):
    """A fresh broker.db: kombu's table and queue-row creation raced across processes
    (an API and a worker starting together), and the losers died of IntegrityError."""
    import subprocess
    import sys
    import time

    from tests.e2e.conftest import ROOT

    broker, go = f"sqla+sqlite:///{tmp_path / 'broker.db'}", tmp_path / "go"
    ready = [tmp_path / f"ready-{i}" for i in range(6)]
    procs = [subprocess.Popen([sys.executable, "-c", DECLARE_QUEUES, broker, str(go), str(at)], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT) for at in ready]
    try:
        deadline = time.monotonic() + 60  # all of them imported and waiting at the start line
        while not all(at.exists() for at in ready) and time.monotonic() < deadline:
            if any(proc.poll() is not None for proc in procs):
                break  # one died on its way there: its output says why
            time.sleep(0.05)
        go.touch()
        outputs = [proc.communicate(timeout=90)[0].decode(errors="replace") for proc in procs]
    finally:
        for proc in procs:
            proc.kill()
    failed = [out[-1500:] for proc, out in zip(procs, outputs, strict=True) if proc.returncode != 0]
    assert not failed, failed
