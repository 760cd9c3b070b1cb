"""Curves of IRL jobs (airl, gail, rl): ``metrics["irl"]`` rows drawn against env steps, in
``curves.png`` (matplotlib) as on the job page (tests/browser/test_dashboard_irl.py)."""

from __future__ import annotations

from app.curves import curves_figure
from app.db.models import Job
from app.db.session import Transaction
from tests.helpers import assert_problem


def irl_metrics(*, discriminator: bool = True, true_return: bool = True, rounds: int = 5) -> dict:
    """An IRL job's metrics as the algorithms store them: one row per round, progress in env steps."""
    rows = [
        {
            "env_steps": 1000 * (i + 1),
            "disc_loss": 0.69 - 0.05 * i if discriminator else None,
            "disc_accuracy": 0.5 + 0.08 * i if discriminator else None,
            "actor_loss": -10.0 - i,
            "critic_loss": 2.0 / (i + 1),
            "alpha": 0.2,
            "learned_return": -5.0 + i,
            "true_return": -1200.0 + 200 * i if true_return else None,
        }
        for i in range(rounds)
    ]
    return {"irl": rows, "env_steps": rows[-1]["env_steps"]}


def lines(ax) -> dict[str, tuple[list, list]]:  # type: ignore[no-untyped-def]
    return {line.get_label(): (list(line.get_xdata()), list(line.get_ydata())) for line in ax.get_lines()}


class TestCurvesFigure:
    def test_airl_panels_against_env_steps(self):
        metrics = irl_metrics()
        figure = curves_figure(metrics, "airl")
        accuracy, losses, learned, true = figure.axes
        steps = [r["env_steps"] for r in metrics["irl"]]
        assert [ax.get_xlabel() for ax in figure.axes] == ["env steps"] * 4
        assert lines(accuracy) == {"accuracy": (steps, [r["disc_accuracy"] for r in metrics["irl"]])}
        assert accuracy.get_ylim() == (0, 1.02)
        assert set(lines(losses)) == {"actor", "critic", "discriminator"}
        assert lines(losses)["critic"] == (steps, [r["critic_loss"] for r in metrics["irl"]])
        assert lines(learned) == {"learned reward": (steps, [r["learned_return"] for r in metrics["irl"]])}
        assert lines(true) == {"true reward": (steps, [r["true_return"] for r in metrics["irl"]])}

    def test_rl_without_a_discriminator_or_env_reward_leaves_those_out(self):
        figure = curves_figure(irl_metrics(discriminator=False, true_return=False), "rl")
        accuracy, losses, learned, true = figure.axes
        assert lines(accuracy) == lines(true) == {} and accuracy.get_legend() is None
        assert set(lines(losses)) == {"actor", "critic"}
        assert set(lines(learned)) == {"learned reward"}

    def test_a_row_missing_a_value_skips_that_point_only(self):
        metrics = irl_metrics()
        metrics["irl"][2]["true_return"] = None  # e.g. no episode ended in that round
        true = curves_figure(metrics, "airl").axes[3]
        assert lines(true)["true reward"][0] == [1000, 2000, 4000, 5000]

    def test_bc_jobs_are_drawn_as_before(self):
        figure = curves_figure({"train_loss": [1.0, 0.5], "val_loss": [1.1, 0.6], "irl": "not rows"}, "bc")
        assert len(figure.axes) == 1 and figure.axes[0].get_xlabel() == "epoch"


def test_curves_png_of_an_irl_job(client):
    with Transaction(client.app.state.sessionmaker) as session:
        job = Job(kind="train", status="running", params={"algorithm": "airl"}, metrics=irl_metrics())
        empty = Job(kind="train", status="running", params={"algorithm": "rl"}, metrics={"irl": []})
        session.add_all([job, empty])
        session.flush()
        ids = job.id, empty.id
    r = client.get(f"/v1/jobs/{ids[0]}/curves.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.content.startswith(b"\x89PNG")
    assert_problem(client.get(f"/v1/jobs/{ids[1]}/curves.png"), 404, "IRL round")
