"""Learning quality of every policy family in real rollouts, where plain MSE cloning fails.

Run: ``python benchmarks/families_quality.py [--only bimodal,pausing,unimodal] [--threads 1]``

Demonstration sets, made by the project's own experts (``learning.envs.demonstrators``):

- ``bimodal``: Reacher-v5, each episode's demonstrator picks elbow up or elbow down at
  random and keeps it (the two pull the elbow opposite ways from the start state, so the
  mean action keeps the arm straight);
- ``pausing``: Reacher-v5, the demonstrator waits before starting and holds still for
  a random stretch mid-way;
- ``unimodal``: the built-in experts of Pendulum-v1, InvertedPendulum-v5 and Reacher-v5
  (today's learning-quality tasks with continuous actions).

Each family trains through ``learning.algos.bc.train_bc`` (the one training loop) with
its default options and a budget of gradient steps (``FAMILIES``; ``mlp``: the standard
preset's 100 epochs, as plain BC); every policy is evaluated on EVAL_EPISODES episodes on reset seeds
disjoint from the demos', chunked families executing chunks by their stored default
(both re-plan every step), and once more with the execution of ``ALSO_EXECUTED``
(``act te0.01``: ACT's temporal ensembling; ``diffusion x4``: 4 steps per chunk). Printed per row: mean +-
std return, success rate (Reacher: final fingertip distance < 2 cm), normalised score
(policy - random) / (demonstrator - random) and the training wall time.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from learning.algos.bc import train_bc
from learning.envs.chunk_execution import Execution
from learning.envs.demonstrators import BimodalReacher, pausing_reacher
from learning.envs.experts import get_expert
from learning.envs.rollout import EvalResult, collect, evaluate, normalized_score, random_baseline
from learning.serving.actor import policy_actor
from learning.train.config import TrainConfig

DEMO_SEED = 0
EVAL_SEED = 1000
EVAL_EPISODES = 20
FAMILIES: dict[str, dict[str, Any]] = {
    "mlp": {},
    "gmm": {"policy_type": "gmm", "max_steps": 2000},
    "act": {"policy_type": "act", "max_steps": 1500},
    "diffusion": {"policy_type": "diffusion", "max_steps": 5000},
}
"""Config overrides per family: default options, a budget of gradient steps."""
ALSO_EXECUTED: dict[str, tuple[str, Execution]] = {
    "act": ("act te0.01", Execution(temporal_ensemble=0.01)),
    "diffusion": ("diffusion x4", Execution(execute_steps=4)),
}
"""A second evaluation of the same trained chunked policy with another chunk execution
(ACT's temporal ensembling at its paper's 0.01; Diffusion Policy's receding horizon of 4)."""


@dataclass(frozen=True)
class Case:
    name: str
    env_id: str
    demos: int
    demonstrator: Callable[[], Any]
    """A fresh demonstrator (episodic ones count steps, so one per collection)."""


CASES = {
    "bimodal": [Case("bimodal", "Reacher-v5", 200, lambda: BimodalReacher(seed=0))],
    "pausing": [Case("pausing", "Reacher-v5", 100, lambda: pausing_reacher(seed=0))],
    "unimodal": [
        Case("expert", "Pendulum-v1", 20, lambda: get_expert("Pendulum-v1")),
        Case("expert", "InvertedPendulum-v5", 10, lambda: get_expert("InvertedPendulum-v5")),
        Case("expert", "Reacher-v5", 50, lambda: get_expert("Reacher-v5")),
    ],
}


@dataclass(frozen=True)
class Row:
    case: Case
    policy: str
    result: EvalResult
    train_s: float | None = None


def run_case(case: Case) -> list[Row]:
    assert DEMO_SEED + case.demos <= EVAL_SEED, "demo and evaluation seeds must not overlap"
    demos = collect(case.demonstrator(), case.env_id, episodes=case.demos, seed=DEMO_SEED)
    demonstrated = evaluate(case.demonstrator(), case.env_id, episodes=EVAL_EPISODES, seed=EVAL_SEED)
    rows = [
        Row(case, "demonstrator", demonstrated),
        Row(case, "random", random_baseline(case.env_id, episodes=EVAL_EPISODES, seed=EVAL_SEED)),
    ]
    for family, overrides in FAMILIES.items():
        started = time.perf_counter()
        trained = train_bc(TrainConfig.from_dict(overrides), demos)
        seconds = time.perf_counter() - started
        actor = policy_actor(trained.policy, seed=EVAL_SEED)
        result = evaluate(actor, case.env_id, episodes=EVAL_EPISODES, seed=EVAL_SEED)
        rows.append(Row(case, family, result, seconds))
        if family in ALSO_EXECUTED:
            label, execution = ALSO_EXECUTED[family]
            actor = policy_actor(trained.policy, execution=execution, seed=EVAL_SEED)
            again = evaluate(actor, case.env_id, episodes=EVAL_EPISODES, seed=EVAL_SEED)
            rows.append(Row(case, label, again))
        print(f"  {case.name:<9} {case.env_id:<20} {family:<10} trained in {seconds:5.1f} s", file=sys.stderr)
    return rows


def _fmt_table(rows: list[Row]) -> str:
    header = (
        f"{'set':<9} {'env':<20} {'demos':>5} {'policy':<13} {'return mean +- std':>21} "
        f"{'success':>7} {'norm':>6} {'train s':>7}"
    )
    lines = [header, "-" * len(header)]
    previous = None
    for row in rows:
        key = (row.case.name, row.case.env_id)
        if previous is not None and key != previous:
            lines.append("")
        first = key != previous
        previous = key
        base = {r.policy: r.result.mean_return for r in rows if (r.case.name, r.case.env_id) == key}
        score = normalized_score(row.result.mean_return, base["random"], base["demonstrator"])
        success = row.result.success_rate
        lines.append(
            f"{row.case.name if first else '':<9} {row.case.env_id if first else '':<20} "
            f"{row.case.demos if first else '':>5} {row.policy:<13} "
            f"{row.result.mean_return:>9.2f} +- {row.result.std_return:<8.2f}"
            f"{'-' if success is None else f'{success:.2f}':>7} "
            f"{'-' if score is None else f'{score:.3f}':>6} "
            f"{'' if row.train_s is None else f'{row.train_s:.1f}':>7}"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default="bimodal,pausing,unimodal", help="comma-separated sets to run")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    started = time.perf_counter()
    rows: list[Row] = []
    for name in args.only.split(","):
        for case in CASES[name]:
            rows.extend(run_case(case))
    print(
        f"Policy families in rollouts: demos on reset seeds {DEMO_SEED}..N-1, evaluation on "
        f"{EVAL_EPISODES} episodes, seeds {EVAL_SEED}..{EVAL_SEED + EVAL_EPISODES - 1}; "
        f"torch threads {torch.get_num_threads()}"
    )
    print(
        "mlp = plain BC (standard preset, 100 epochs); gmm/act/diffusion: default options, max_steps "
        + ", ".join(f"{k} {v['max_steps']}" for k, v in FAMILIES.items() if "max_steps" in v)
        + "; norm = (policy - random) / (demonstrator - random)"
    )
    print()
    print(_fmt_table(rows))
    print()
    print(f"total wall time {time.perf_counter() - started:.1f} s")


if __name__ == "__main__":
    main()
