"""The job page of an IRL job (airl, gail, rl): its rounds drawn against env steps. A real
browser against a real API; the job rows hold the metrics the algorithms store."""

from __future__ import annotations

from playwright.sync_api import expect

from app.db.models import Job
from app.db.session import make_engine, make_sessionmaker
from tests.app.test_irl_curves import irl_metrics
from tests.browser.test_dashboard_cameras import sign_in


def add_job(service, metrics: dict, **params) -> str:  # type: ignore[no-untyped-def]
    engine = make_engine(service.env["BCSERVE_DATABASE_URL"])
    with make_sessionmaker(engine).begin() as session:
        job = Job(kind="train", status="succeeded", progress=1.0, metrics=metrics,
                  params={"policy_name": "irl", **params})
        session.add(job)
        session.flush()
        job_id = job.id
    engine.dispose()
    return job_id


def series(page, metric: str) -> dict[str, int]:  # type: ignore[no-untyped-def]
    """{series name: points drawn} of one chart of the page."""
    lines = page.locator(f'figure[data-metric="{metric}"] polyline')
    return {lines.nth(i).get_attribute("data-series"): int(lines.nth(i).get_attribute("data-points"))
            for i in range(lines.count())}


def test_irl_rounds_are_drawn_against_env_steps(page, live_service, page_errors, screenshot):
    airl = add_job(live_service, irl_metrics(rounds=6), algorithm="airl", dataset_id="d" * 32)
    rl = add_job(live_service, irl_metrics(discriminator=False, true_return=False, rounds=4), algorithm="rl",
                 dataset_id=None, env_id="Pendulum-v1", reward={"policy": "pend", "version": 1})

    sign_in(page, live_service, f"/ui/jobs/{airl}")
    expect(page.locator("#curves-card")).to_be_visible()
    figures = page.locator("#curves figure")
    expect(figures).to_have_count(4)
    assert [figures.nth(i).get_attribute("data-metric") for i in range(4)] == [
        "discriminator accuracy", "loss", "learned return", "true return"]
    assert series(page, "discriminator accuracy") == {"accuracy": 6}
    assert series(page, "loss") == {"actor": 6, "critic": 6, "discriminator": 6}
    assert series(page, "learned return") == {"learned reward": 6}
    assert series(page, "true return") == {"true reward": 6}
    expect(page.locator('figure[data-metric="loss"] .axis-label').first).to_have_text("env steps")
    expect(page.locator('dd[data-fact="Env steps"]')).to_have_text("6,000")
    screenshot("airl")

    page.goto(f"{live_service.url}/ui/jobs/{rl}")
    # rl has no discriminator, and this env no true reward: those panels are left out
    expect(page.locator("#curves figure")).to_have_count(2)
    assert series(page, "loss") == {"actor": 4, "critic": 4}
    assert series(page, "learned return") == {"learned reward": 4}
    expect(page.locator("#job-facts")).to_contain_text("on the learned reward of pend v1 in Pendulum-v1")
    assert [e for e in page_errors if "Failed to load resource" not in e] == []


def test_a_version_with_a_learned_reward_says_so(page, live_service, page_errors):
    from learning.algos.bc import train_bc
    from learning.data.demonstrations import ActionSpec
    from learning.irl.reward import LearnedReward, RewardSpec
    from learning.train.config import TrainConfig
    from tests.app.test_policies import demos
    from tests.client.conftest import register

    env = live_service.env
    policy = train_bc(TrainConfig(hidden_dims=(8,), epochs=1), demos("continuous", n=100)).policy
    reward = LearnedReward(RewardSpec(kind="airl", observation_dim=4, hidden_dims=(8,),
                                      action=ActionSpec("continuous", 2, None, [-5.0, -5.0], [5.0, 5.0])))
    artifacts = f"file://{env['BCSERVE_DATA_DIR']}/artifacts"
    register(env["BCSERVE_DATABASE_URL"], artifacts, "with-reward", policy)  # v1: none
    register(env["BCSERVE_DATABASE_URL"], artifacts, "with-reward", policy, reward=reward)  # v2
    sign_in(page, live_service, "/ui/policies/with-reward")
    badge = page.locator('#versions-table tr[data-version="2"] .badge.reward')
    expect(badge).to_have_text("reward")
    assert badge.get_attribute("title").startswith("airl reward, state only")
    expect(page.locator('#versions-table tr[data-version="1"] .badge.reward')).to_have_count(0)
    assert [e for e in page_errors if "Failed to load resource" not in e] == []
