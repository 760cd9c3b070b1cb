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
