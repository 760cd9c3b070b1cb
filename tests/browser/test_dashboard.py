"""The dashboard in a real browser, against a real API with keys and a real worker process.

The walk a new user takes: enter the key, upload demonstrations, train, watch the job
progress and its learning curves, promote and roll back, evaluate, read the returns.
"""

from __future__ import annotations

import io
import re

import httpx
import numpy as np
import pytest
from playwright.sync_api import expect

from tests.browser.conftest import ADMIN_KEY, READ_KEY

pytestmark = pytest.mark.slow
JOB_TIMEOUT_MS = 180_000
TRAIN_EPOCHS = 400
"""Epochs of the watched training job: it must run for longer than a few dashboard polls."""


@pytest.fixture(scope="module")
def service(start_live_service):
    """API with admin and read keys, and one worker."""
    return start_live_service(workers=1, BCSERVE_API_KEYS=f"{ADMIN_KEY}:admin,{READ_KEY}:read")


def api(service, key: str = ADMIN_KEY) -> httpx.Client:
    return httpx.Client(base_url=service.url, timeout=60, headers={"Authorization": f"Bearer {key}"})


def cartpole_demos(path, episodes: int = 12, length: int = 60) -> None:
    """CartPole-shaped demonstrations acting on the pole's lean (a reasonable controller)."""
    rng = np.random.default_rng(0)
    obs = rng.normal(scale=0.05, size=(episodes * length, 4)).astype(np.float32)
    actions = (obs[:, 2] + 0.5 * obs[:, 3] > 0).astype(np.int64)
    buf = io.BytesIO()
    np.savez(buf, observations=obs, actions=actions, episode_ids=np.repeat(np.arange(episodes), length))
    path.write_bytes(buf.getvalue())


def sign_in(page, service, key: str = ADMIN_KEY, path: str = "/ui/datasets") -> None:
    """Open a page; the key dialog opens by itself on a server with keys; the key is kept."""
    page.goto(service.url + path)
    expect(page.locator("#key-dialog")).to_be_visible()
    page.fill("#key-input", key)
    page.click("#key-dialog button[value=save]")
    expect(page.locator("#key-button")).to_have_text("API key ✓")


def wait_job(page, status: str = "succeeded") -> None:
    expect(page.locator("#job-status")).to_have_text(status, timeout=JOB_TIMEOUT_MS)


def uncaught(page_errors) -> list[str]:
    """Page errors other than the browser's own log line for each 4xx answer."""
    return [e for e in page_errors if "Failed to load resource" not in e]


def test_upload_train_watch_promote_rollback_evaluate(page, service, screenshot, page_errors, tmp_path):
    demos = tmp_path / "cartpole.npz"
    cartpole_demos(demos)
    sign_in(page, service)

    # upload
    page.set_input_files("#upload-form input[name=file]", str(demos))
    page.fill("#upload-form input[name=name]", "walk-demos")
    page.select_option("#upload-form select[name=env_id]", "CartPole-v1")
    page.click("#upload-form button[type=submit]")
    page.wait_for_url(re.compile(r"/ui/datasets/[0-9a-f]{32}$"))
    dataset_id = page.url.rsplit("/", 1)[1]
    expect(page.locator("#dataset-name")).to_have_text("walk-demos")
    expect(page.locator("#dataset-facts")).to_contain_text("720")  # transitions
    expect(page.locator("#dataset-warnings li").first).to_be_visible()  # e.g. no rewards
    screenshot("1-dataset")
    with page.expect_download() as download:
        page.click("#download")
    assert download.value.path().read_bytes() == demos.read_bytes()  # with the key, as uploaded

    # train, and watch it run without reloading
    page.fill("#train-form input[name=policy_name]", "walker")
    # long enough that a poll sees it running on a loaded box (150 epochs once ran between two)
    page.fill("#train-form input[name=epochs]", str(TRAIN_EPOCHS))
    page.fill("#train-form textarea[name=config]", '{"hidden_dims": [128, 128], "batch_size": 32}')
    page.click("#train-form button[type=submit]")
    page.wait_for_url(re.compile(r"/ui/jobs/[0-9a-f]{32}$"))
    job_id = page.url.rsplit("/", 1)[1]
    expect(page.locator("#job-status")).to_have_text("running", timeout=JOB_TIMEOUT_MS)
    expect(page.locator("#curves polyline").first).to_be_attached(timeout=60_000)
    running_epoch = int(page.locator("#job-facts dd[data-fact=Epoch]").inner_text())
    screenshot("2-training-running")
    wait_job(page)
    with api(service) as client:
        metrics = client.get(f"/v1/jobs/{job_id}").json()["metrics"]
    assert running_epoch < metrics["epoch"] == TRAIN_EPOCHS
    loss = page.locator('figure[data-metric=loss] polyline[data-series="validation"]')
    assert int(loss.get_attribute("data-points")) == len(metrics["val_loss"]) == TRAIN_EPOCHS  # every point
    expect(page.locator('figure[data-metric=accuracy]')).to_be_visible()  # discrete actions
    screenshot("3-training-done")

    # a second version from the same dataset, then promote one and roll back
    with api(service) as client:
        second = client.post("/v1/training-jobs", json={
            "dataset_id": dataset_id, "policy_name": "walker", "config": {"epochs": 5},
        }).json()
    page.goto(f"{service.url}/ui/jobs/{second['id']}")
    wait_job(page)
    page.click("#result a")
    page.wait_for_url(f"{service.url}/ui/policies/walker")
    expect(page.locator("#versions-table tbody tr")).to_have_count(2)
    expect(page.locator('#versions-table tr[data-version="1"]')).to_contain_text("mlp")
    page.click('#versions-table tr[data-version="1"] button[data-action=promote]')
    expect(page.locator('#aliases-table tr[data-alias="production"] td.num')).to_have_text("v1")
    page.click('#versions-table tr[data-version="2"] button[data-action=promote]')
    expect(page.locator('#aliases-table tr[data-alias="production"] td.num')).to_have_text("v2")
    with api(service) as client:
        ask = {"policy": "walker", "observation": [0, 0, 0.05, 0]}
        assert client.post("/v1/predict", json=ask).json()["version"] == 2
        page.click("#aliases-table button[data-action=rollback]")
        expect(page.locator('#aliases-table tr[data-alias="production"] td.num')).to_have_text("v1")
        assert client.post("/v1/predict", json=ask).json()["version"] == 1  # the very next call
    history = page.locator("#history-table tbody tr")
    expect(history).to_have_count(3)
    expect(history.first).to_contain_text("v2 → v1")
    expect(history.first).to_contain_text("BCSERVE_API_KEYS[0]")

    # describe a version
    page.click('#versions-table tr[data-version="1"] >> text=Edit')
    page.fill("#notes-form textarea[name=description]", "150 epochs, 128x128")
    page.fill("#notes-form input[name=tags]", "stage=production, owner=browser-test")
    page.click("#notes-form button[value=save]")
    row = page.locator('#versions-table tr[data-version="1"]')
    expect(row).to_contain_text("150 epochs, 128x128")
    expect(row).to_contain_text("owner=browser-test")
    screenshot("4-policy-promoted")

    # evaluate from the policy page's link, on the environments page
    row.locator("text=Evaluate").click()
    page.wait_for_url(re.compile(r"/ui/envs\?"))
    expect(page.locator("#evaluate-form select[name=policy]")).to_have_value("walker")
    expect(page.locator("#evaluate-form input[name=version]")).to_have_value("1")
    page.fill("#evaluate-form input[name=episodes]", "6")
    page.click("#evaluate-form button[type=submit]")
    page.wait_for_url(re.compile(r"/ui/jobs/[0-9a-f]{32}$"))
    wait_job(page)
    expect(page.locator("#result")).to_contain_text("Success rate")
    assert page.locator("#result svg rect.bar").count() >= 1  # the return distribution
    screenshot("5-evaluation")
    page.goto(f"{service.url}/ui/policies/walker")
    expect(page.locator("#evaluations .evaluation-block")).to_have_count(1)
    assert page.locator('#versions-table tr[data-version="1"] td').nth(8).inner_text() != "—"
    screenshot("6-policy-evaluated")
    assert uncaught(page_errors) == []


def test_collect_demonstrations_from_the_environments_page(page, service, screenshot):
    sign_in(page, service, path="/ui/envs")
    collect = page.locator("#collect-form")
    collect.locator("select[name=env_id]").select_option("CartPole-v1")
    collect.locator("input[name=name]").fill("expert-cartpole")
    collect.locator("input[name=episodes]").fill("2")
    collect.locator("button[type=submit]").click()
    page.wait_for_url(re.compile(r"/ui/jobs/[0-9a-f]{32}$"))
    wait_job(page)
    page.click("#result a")
    expect(page.locator("#dataset-name")).to_have_text("expert-cartpole")
    expect(page.locator("#dataset-facts")).to_contain_text(re.compile(r"Episode return\s*\d"))  # with rewards
    screenshot("collected")


def test_a_form_cannot_be_sent_before_its_script_has_bound_it(page, service):
    """A click that comes before the page's script must not fall through to the browser's own
    submission (a GET of the page itself with the fields in the query, which does nothing)."""
    sign_in(page, service)
    held = []
    page.route("**/ui/static/envs.js", held.append)
    page.goto(service.url + "/ui/envs", wait_until="domcontentloaded")
    for _ in range(200):
        if held:
            break
        page.wait_for_timeout(50)
    assert held, "the page never asked for its script"
    button = page.locator("#collect-form button[type=submit]")
    expect(button).to_be_disabled()
    page.fill("#collect-form input[name=name]", "too-early")
    button.click(force=True)
    page.wait_for_timeout(300)
    assert page.url == service.url + "/ui/envs"
    held[0].continue_()
    expect(button).to_be_enabled()


def test_bad_form_values_get_the_apis_reason(page, service, screenshot, page_errors, tmp_path):
    sign_in(page, service, path="/ui/envs")
    collect = page.locator("#collect-form")
    collect.locator("select[name=env_id]").select_option("CartPole-v1")
    collect.locator("input[name=name]").fill("too-many")
    collect.locator("input[name=episodes]").fill("5000")
    collect.locator("button[type=submit]").click()
    expect(collect.locator(".form-error")).to_contain_text("episodes")
    expect(collect.locator(".form-error")).to_contain_text("1000")

    evaluate = page.locator("#evaluate-form")
    evaluate.locator("input[name=version]").fill("nope")
    evaluate.locator("button[type=submit]").click()
    expect(evaluate.locator(".form-error")).to_be_visible()  # no policy at all, or no alias 'nope'
    screenshot("envs-errors")

    page.goto(f"{service.url}/ui/datasets")
    junk = tmp_path / "notes.txt"
    junk.write_text("these are not demonstrations")
    page.set_input_files("#upload-form input[name=file]", str(junk))
    page.fill("#upload-form input[name=name]", "junk")
    page.fill("#upload-form input[name=goal_dims]", "a,b")
    page.click("#upload-form button[type=submit]")
    error = page.locator("#upload-form .form-error")
    expect(error).to_be_visible()
    assert re.search(r"goal_dims|format|read", error.inner_text(), re.I), error.inner_text()
    screenshot("upload-error")
    for text in (page.content(),):
        assert "Traceback" not in text and "Internal server error" not in text
    assert uncaught(page_errors) == []


def test_read_only_key_sees_why_it_cannot_promote(page, service, page_errors):
    with api(service) as client:
        datasets = client.get("/v1/datasets").json()["data"]
        policies = client.get("/v1/policies").json()
    if not policies:
        pytest.skip("needs the walk-through's policy")  # runs after it in file order
    name = policies[0]["name"]
    sign_in(page, service, key=READ_KEY, path=f"/ui/policies/{name}")
    page.locator("#versions-table button[data-action=promote]").first.click()
    expect(page.locator("#policy-error")).to_contain_text("read-only")
    page.locator("#alias-form input[name=alias]").fill("bad alias!")
    page.locator("#alias-form input[name=version]").fill("1")
    page.locator("#alias-form button").click()
    expect(page.locator("#alias-error")).to_be_visible()
    assert datasets  # the read key lists what the admin made
    assert uncaught(page_errors) == []


def test_cancel_a_running_job_from_the_list(page, service, screenshot):
    with api(service) as client:
        dataset = client.get("/v1/datasets").json()["data"][0]
        job = client.post("/v1/training-jobs", json={
            "dataset_id": dataset["id"], "policy_name": "cancel-me", "config": {"epochs": 100000},
        }).json()
    sign_in(page, service, path="/ui/jobs")
    row = page.locator(f'#jobs-table tr[data-job="{job["id"]}"]')
    expect(row).to_have_attribute("data-status", "running", timeout=JOB_TIMEOUT_MS)
    screenshot("running")
    row.locator("button", has_text="Cancel").click()
    expect(page.locator(f'#jobs-table tr[data-job="{job["id"]}"]')).to_have_attribute(
        "data-status", "cancelled", timeout=60_000)
    screenshot("cancelled")


def test_failed_job_shows_its_error_not_a_trace(page, service, screenshot):
    """A job that fails in the worker (its policy's weights vanished) shows the readable reason."""
    from sqlalchemy import create_engine, select

    from app.db.models import PolicyVersion

    engine = create_engine(service.env["BCSERVE_DATABASE_URL"])
    with engine.connect() as conn:
        newest = select(PolicyVersion.policy_name, PolicyVersion.version, PolicyVersion.weights_sha256)
        row = conn.execute(newest.order_by(PolicyVersion.id.desc())).first()
    engine.dispose()
    if row is None:
        pytest.skip("needs the walk-through's policy")
    name, version, sha = row
    (service.directory / "var" / "artifacts" / sha[:2] / sha[2:4] / sha).unlink()
    with api(service) as client:
        job = client.post("/v1/evaluations", json={"policy": name, "version": version, "episodes": 2,
                                                   "env_id": "CartPole-v1"}).json()
    sign_in(page, service, path=f"/ui/jobs/{job['id']}")
    wait_job(page, "failed")
    error = page.locator("#job-error")
    expect(error).to_be_visible()
    assert error.inner_text().strip() and "Traceback" not in error.inner_text()
    expect(page.locator("#cancel")).to_be_hidden()
    screenshot("failed")
