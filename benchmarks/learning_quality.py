"""Learning quality of ``learning.algos.bc.train_bc`` on the built-in experts' demonstrations.

Run: ``python benchmarks/learning_quality.py [--quick] [--threads 1]``
(full: about 1.5 minutes on 2 shared cores; ``--quick``: about 25 s, no ensemble rows).

For each environment, N expert episodes are collected on reset seeds 0..N-1 (the small
demo counts a user would upload) and every policy is evaluated on EVAL_EPISODES episodes
on reset seeds EVAL_SEED.., disjoint from the demos'. Printed rows per environment:

- ``expert``: the built-in controller (``learning.envs.experts.get_expert``);
- ``random``: the uniform random policy on the same evaluation seeds;
- ``bc``: ``train_bc`` with the default config (the ``standard`` preset);
- ``bc x5``: the same with ``ensemble_size=5`` (skipped by ``--quick``);
- ``naive``: the same single-member BC with ``normalize_observations=False``, i.e. the
  textbook MLP on raw inputs and raw action targets, on the environments whose expert is
  LQR around upright (Pendulum-v1's hold phase, InvertedPendulum-v5), where the
  observations the demos cover are narrow.

Columns: mean +- std (ddof=0) of the evaluation returns, success rate where the env has a
rule, the normalised score (policy - random) / (expert - random), the training wall time
(the whole ``train_bc`` call) and the epoch whose weights were kept (lowest validation
loss). Everything is seeded, so a rerun on the same code prints the same returns; the
wall times depend on the machine's load.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from learning.algos.bc import TrainResult, train_bc
from learning.envs.experts import get_expert
from learning.envs.rollout import EvalResult, collect, evaluate, normalized_score, random_baseline
from learning.runtime import configure_torch
from learning.train.config import PRESETS, TrainConfig

DEMO_SEED = 0
EVAL_SEED = 1000
EVAL_EPISODES = 20
ENSEMBLE_SIZE = 5


@dataclass(frozen=True)
class Case:
    env_id: str
    demos: int
    """Expert episodes to train on."""
    naive: bool
    """Also train the un-normalised reference (narrow LQR data)."""


CASES = (
    Case("CartPole-v1", 10, naive=False),
    Case("Pendulum-v1", 20, naive=True),
    Case("InvertedPendulum-v5", 10, naive=True),
    Case("Reacher-v5", 50, naive=False),
)


@dataclass(frozen=True)
class Row:
    env_id: str
    policy: str
    result: EvalResult
    train_s: float | None = None
    best_epoch: str = ""


def _evaluate_bc(env_id: str, trained: TrainResult) -> EvalResult:
    policy = trained.policy
    return evaluate(lambda obs: policy.predict(obs).actions, env_id, episodes=EVAL_EPISODES, seed=EVAL_SEED)


def _train(config: TrainConfig, demos) -> tuple[TrainResult, float]:
    started = time.perf_counter()
    trained = train_bc(config, demos)
    return trained, time.perf_counter() - started


def run_case(case: Case, quick: bool) -> tuple[list[Row], int]:
    assert DEMO_SEED + case.demos <= EVAL_SEED, "demo and evaluation seeds must not overlap"
    expert = get_expert(case.env_id)
    demos = collect(expert, case.env_id, episodes=case.demos, seed=DEMO_SEED)
    rows = [
        Row(case.env_id, "expert", evaluate(expert, case.env_id, episodes=EVAL_EPISODES, seed=EVAL_SEED)),
        Row(case.env_id, "random", random_baseline(case.env_id, episodes=EVAL_EPISODES, seed=EVAL_SEED)),
    ]
    standard = PRESETS["standard"]
    variants = [("bc", standard)]
    if not quick:
        variants.append((f"bc x{ENSEMBLE_SIZE}", TrainConfig.from_dict({"ensemble_size": ENSEMBLE_SIZE})))
    if case.naive:
        variants.append(("naive (no norm)", TrainConfig.from_dict({"normalize_observations": False})))
    for name, config in variants:
        trained, seconds = _train(config, demos)
        epochs = len(trained.history)
        rows.append(
            Row(
                case.env_id,
                name,
                _evaluate_bc(case.env_id, trained),
                seconds,
                f"{trained.best_epoch}/{epochs}",
            )
        )
        print(f"  {case.env_id:<20} {name:<16} trained in {seconds:5.1f} s", file=sys.stderr, flush=True)
    return rows, demos.num_transitions


def _fmt_table(rows: list[Row], transitions: dict[str, int], demos: dict[str, int]) -> str:
    header = (
        f"{'env':<20} {'demos':>10} {'policy':<16} {'return mean +- std':>23} "
        f"{'success':>7} {'norm':>6} {'train s':>7} {'best ep':>7}"
    )
    lines = [header, "-" * len(header)]
    previous = None
    for row in rows:
        if previous is not None and row.env_id != previous:
            lines.append("")
        previous = row.env_id
        base = {r.policy: r.result.mean_return for r in rows if r.env_id == row.env_id}
        score = normalized_score(row.result.mean_return, base["random"], base["expert"])
        success = row.result.success_rate
        demo_text = f"{demos[row.env_id]}ep/{transitions[row.env_id]}" if row.policy == "expert" else ""
        lines.append(
            f"{row.env_id if row.policy == 'expert' else '':<20} {demo_text:>10} {row.policy:<16} "
            f"{row.result.mean_return:>11.2f} +- {row.result.std_return:<8.2f}"
            f"{'-' if success is None else f'{success:.2f}':>7} "
            f"{'-' if score is None else f'{score:.3f}':>6} "
            f"{'' if row.train_s is None else f'{row.train_s:.1f}':>7} {row.best_epoch:>7}"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="skip the ensemble rows (under a minute)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    parser.add_argument(
        "--keep-subnormals", action="store_true",
        help="torch's default float mode instead of bcserve's flushing (to compare scores)",
    )
    args = parser.parse_args()
    configure_torch(args.threads)
    if args.keep_subnormals:
        torch.set_flush_denormal(False)

    started = time.perf_counter()
    rows: list[Row] = []
    transitions: dict[str, int] = {}
    for case in CASES:
        case_rows, n = run_case(case, args.quick)
        rows.extend(case_rows)
        transitions[case.env_id] = n
    demos = {case.env_id: case.demos for case in CASES}

    standard = PRESETS["standard"]
    print(
        f"BC learning quality ({'quick' if args.quick else 'full'}): demos on reset seeds "
        f"{DEMO_SEED}..N-1, evaluation on {EVAL_EPISODES} episodes, seeds {EVAL_SEED}.."
        f"{EVAL_SEED + EVAL_EPISODES - 1}; torch threads {torch.get_num_threads()}, subnormals "
        f"{'kept (torch default)' if args.keep_subnormals else 'flushed (as bcserve runs)'}"
    )
    print(
        f"config: standard preset (hidden {list(standard.hidden_dims)}, lr {standard.lr}, "
        f"batch {standard.batch_size}, epochs {standard.epochs}, val_split {standard.val_split}); "
        f"'bc x{ENSEMBLE_SIZE}' = ensemble_size {ENSEMBLE_SIZE}; "
        "'naive' = normalize_observations false"
    )
    print("demos = expert episodes/transitions; norm = (policy - random) / (expert - random)")
    print()
    print(_fmt_table(rows, transitions, demos))
    print()
    print(f"total wall time {time.perf_counter() - started:.1f} s")


if __name__ == "__main__":
    main()
