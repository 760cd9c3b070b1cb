"""Learning quality of every policy family in real rollouts, where plain MSE cloning fails.

Run: ``python benchmarks/families_quality.py [--only bimodal,pausing,unimodal,pixels] [--families mlp,act]
[--envs bcserve/InvertedPendulumPixels-v0]
[--episodes 20] [--train-seeds 0,1,2] [--family-options JSON] [--also-executed JSON] [--threads 1]
[--jobs 1]``

``--family-options '{"diffusion": {"execute_steps": 4}, "act": {"max_steps": 3000}}'`` changes
a family's config (its options, including the stored default execution, and the common ones)
over ``FAMILIES``; ``--also-executed '{"diffusion": {"execute_steps": 4}}'`` replaces the
extra evaluation executions of ``ALSO_EXECUTED`` (``{}``: none). ``--train-seeds`` trains every
family once per seed (rows ``act s1``...) and adds a table of the mean, std and range over the
seeds of success and normalised score per family (and execution) and set. ``--jobs N`` runs N
cases (set x env) at once in worker processes; the table is the same.

Demonstration sets, made by the project's own experts (``learning.envs.demonstrators``):

- ``bimodal``: Reacher-v5, each episode's demonstrator picks elbow up or elbow down at
  random and keeps it (the two pull the elbow opposite ways from the start state, so the
  mean action keeps the arm straight);
- ``pausing``: Reacher-v5, the demonstrator waits before starting and holds still for
  a random stretch mid-way;
- ``unimodal``: the built-in experts of CartPole-v1, Pendulum-v1, InvertedPendulum-v5 and
  Reacher-v5 (today's learning-quality tasks; CartPole's actions are discrete, which only
  ``mlp`` learns: the continuous families are left out of its rows);
- ``pixels``: the built-in experts of the camera envs (``learning.envs.pixels``), acting on
  the privileged state: ReacherPixels-v0 (arm state + a 64x64 top camera, the target only in
  the picture) and InvertedPendulumPixels-v0 (a 64x64 side camera, no state; its expert is
  demonstrated under executed-action noise, DART: ``PixelTask.demonstration_noise``; act and
  diffusion see ``history`` 1 past frame there, rows ``act h1``: one frame shows no velocity).
  Camera policies train on frames and state (at most ``camera_max_steps`` steps by default);
  ``mlp state only`` is plain BC on the same episodes without their frames (where there is a
  state), to show what the camera adds.

Each family trains through ``learning.algos.bc.train_bc`` (the one training loop) with the
service's defaults only (``FAMILIES``: each family's own training length, ``FamilyConfig.TRAINING``,
else the standard preset's 100 epochs); every policy is
evaluated on ``--episodes`` (20) episodes on reset seeds disjoint from the demos', chunked
families executing chunks by their stored default (act's chosen at the end of training from
the data, ``learning.train.execution``, and printed with the training time; diffusion re-plans
every step), and once more
with the execution of ``ALSO_EXECUTED`` (``act te0.01``: ACT's temporal ensembling;
``diffusion x4``: 4 steps per chunk). Printed per row: mean +- std return, success rate
(Reacher: final fingertip distance < 2 cm), normalised score (policy - random) /
(demonstrator - random) and the training wall time.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import statistics
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from typing import Any

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from learning.algos.bc import train_bc
from learning.envs.chunk_execution import Execution
from learning.envs.demonstrators import BimodalReacher, pausing_reacher
from learning.envs.experts import get_expert
from learning.envs.rollout import EvalResult, collect, evaluate, normalized_score, random_baseline
from learning.models.registry import get_family
from learning.serving.actor import policy_actor
from learning.train.config import TrainConfig

DEMO_SEED = 0
EVAL_SEED = 1000
EVAL_EPISODES = 20
FAMILIES: dict[str, dict[str, Any]] = {
    name: {"policy_type": name} for name in ("mlp", "gmm", "act", "diffusion")
}
"""Each family with the service's defaults and nothing else, as a user who sends only
``policy_type`` gets them (figures taken with per-family step budgets do not count: an
option a family needs belongs in its defaults). ``--family-options`` tries others."""
ALSO_EXECUTED: dict[str, Execution] = {
    "act": Execution(temporal_ensemble=0.01),
    "diffusion": Execution(execute_steps=4),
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
    history: int | None = None
    """Past observations given to the families that take a ``history`` (act, diffusion), as the
    task asks (a camera-only pendulum: a velocity needs two frames); None: their defaults."""


CASES = {
    "bimodal": [Case("bimodal", "Reacher-v5", 200, lambda: BimodalReacher(seed=0))],
    "pausing": [Case("pausing", "Reacher-v5", 100, lambda: pausing_reacher(seed=0))],
    "unimodal": [
        Case("expert", "CartPole-v1", 10, lambda: get_expert("CartPole-v1")),
        Case("expert", "Pendulum-v1", 20, lambda: get_expert("Pendulum-v1")),
        Case("expert", "InvertedPendulum-v5", 10, lambda: get_expert("InvertedPendulum-v5")),
        Case("expert", "Reacher-v5", 50, lambda: get_expert("Reacher-v5")),
    ],
    "pixels": [
        Case("pixels", "bcserve/ReacherPixels-v0", 100, lambda: get_expert("bcserve/ReacherPixels-v0")),
        Case(
            "pixels", "bcserve/InvertedPendulumPixels-v0", 10,
            lambda: get_expert("bcserve/InvertedPendulumPixels-v0"), history=1,
        ),
    ],
}


@dataclass(frozen=True)
class Row:
    case: Case
    policy: str
    result: EvalResult
    train_s: float | None = None


def execution_label(family: str, execution: Execution) -> str:
    """``act te0.01`` (temporal ensembling), ``diffusion x4`` (4 steps per chunk)."""
    if execution.temporal_ensemble is not None:
        return f"{family} te{execution.temporal_ensemble:g}"
    return f"{family} x{execution.execute_steps}"


@dataclass(frozen=True)
class Plan:
    families: dict[str, dict[str, Any]]
    """Config overrides per family trained."""
    also_executed: dict[str, Execution]
    episodes: int
    train_seeds: tuple[int, ...]


def run_case(case: Case, plan: Plan) -> list[Row]:
    assert DEMO_SEED + case.demos <= EVAL_SEED, "demo and evaluation seeds must not overlap"
    episodes = plan.episodes
    demos = collect(case.demonstrator(), case.env_id, episodes=case.demos, seed=DEMO_SEED)
    demonstrated = evaluate(case.demonstrator(), case.env_id, episodes=episodes, seed=EVAL_SEED)
    rows = [
        Row(case, "demonstrator", demonstrated),
        Row(case, "random", random_baseline(case.env_id, episodes=episodes, seed=EVAL_SEED)),
    ]
    discrete = demos.action_spec.type == "discrete"
    for family, overrides in plan.families.items():
        if discrete and not get_family(overrides.get("policy_type", "mlp")).discrete:
            continue  # continuous actions only
        label = family
        takes_history = "history" in get_family(overrides.get("policy_type", "mlp")).config.option_names()
        if case.history is not None and takes_history:
            overrides, label = {"history": case.history, **overrides}, f"{family} h{case.history}"
        for seed in plan.train_seeds:
            name = label if len(plan.train_seeds) == 1 else f"{label} s{seed}"
            started = time.perf_counter()
            trained = train_bc(TrainConfig.from_dict({**overrides, "seed": seed}), demos)
            seconds = time.perf_counter() - started
            actor = policy_actor(trained.policy, seed=EVAL_SEED)
            result = evaluate(actor, case.env_id, episodes=episodes, seed=EVAL_SEED)
            rows.append(Row(case, name, result, seconds))
            if family in plan.also_executed:
                execution = plan.also_executed[family]
                actor = policy_actor(trained.policy, execution=execution, seed=EVAL_SEED)
                again = evaluate(actor, case.env_id, episodes=episodes, seed=EVAL_SEED)
                other = execution_label(family, execution)  # not ``label``: the next seeds' rows keep it
                rows.append(Row(case, other if len(plan.train_seeds) == 1 else f"{other} s{seed}", again))
            line = f"  {case.name:<9} {case.env_id:<33} {name:<10} trained in {seconds:5.1f} s"
            chosen = [n for n in trained.notes if n.startswith("execution:")]
            line += "".join(f"; {n}" for n in chosen)  # the default execution act chose from the data
            print(line, file=sys.stderr, flush=True)
    if demos.images and demos.observation_dim:  # the same episodes without their frames
        started = time.perf_counter()
        trained = train_bc(TrainConfig(), replace(demos, images={}))
        result = evaluate(policy_actor(trained.policy), case.env_id, episodes=episodes, seed=EVAL_SEED)
        rows.append(Row(case, "mlp state only", result, time.perf_counter() - started))
    return rows


def _length(overrides: dict[str, Any]) -> str:
    """The training length and default execution a family's config resolves to."""
    config = TrainConfig.from_dict(overrides)
    length = f"max_steps {config.max_steps}" if config.max_steps else f"{config.epochs} epochs"
    if config.camera_max_steps is not None:
        length += f" (camera data: at most {config.camera_max_steps} steps)"
    if config.early_stopping_patience is not None:
        length += f", patience {config.early_stopping_patience}"
    options = config.family_options.to_dict()
    if options.get("temporal_ensemble") is not None:
        length += f", executes te{options['temporal_ensemble']:g}"
    elif options.get("execute_steps") is not None:
        length += f", executes x{options['execute_steps']}"
    elif "execute_steps" in options:
        length += ", executes as chosen at the end of training"
    return length


def _fmt_table(rows: list[Row]) -> str:
    header = (
        f"{'set':<9} {'env':<33} {'demos':>5} {'policy':<17} {'return mean +- std':>21} "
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
            f"{row.case.name if first else '':<9} {row.case.env_id if first else '':<33} "
            f"{row.case.demos if first else '':>5} {row.policy:<17} "
            f"{row.result.mean_return:>9.2f} +- {row.result.std_return:<8.2f}"
            f"{'-' if success is None else f'{success:.2f}':>7} "
            f"{'-' if score is None else f'{score:.3f}':>6} "
            f"{'' if row.train_s is None else f'{row.train_s:.1f}':>7}"
        )
    return "\n".join(lines)


def _seed_label(policy: str) -> tuple[str, bool]:
    """``act te0.01 s2`` -> (``act te0.01``, True); a row without a seed suffix is itself."""
    head, _, tail = policy.rpartition(" s")
    return (head, True) if head and tail.isdigit() else (policy, False)


def _spread(maybe: list[float | None]) -> str:
    """``mean +- std (min..max)``; ``-`` where a row has no such figure."""
    values = [v for v in maybe if v is not None]
    if len(values) < len(maybe):
        return "-"
    mean = statistics.fmean(values)
    std = statistics.pstdev(values) if len(values) > 1 else 0.0
    return f"{mean:.3f} +- {std:.3f} ({min(values):.2f}..{max(values):.2f})"


def _fmt_seeds(rows: list[Row]) -> str:
    """Per set, env and policy (execution): mean +- std (min..max) over the training seeds of
    success and normalised score, and the mean training time."""
    groups: dict[tuple[str, str, str], list[Row]] = {}
    for row in rows:
        label, seeded = _seed_label(row.policy)
        if seeded:
            groups.setdefault((row.case.name, row.case.env_id, label), []).append(row)
    header = (
        f"{'set':<9} {'env':<33} {'policy':<15} {'seeds':>5} {'success mean +- std (range)':>29} "
        f"{'norm mean +- std (range)':>29} {'train s':>7}"
    )
    lines = [header, "-" * len(header)]
    for (name, env_id, label), members in groups.items():
        case = [r for r in rows if (r.case.name, r.case.env_id) == (name, env_id)]
        base = {r.policy: r.result.mean_return for r in case}
        low, high = base["random"], base["demonstrator"]
        scores = [normalized_score(r.result.mean_return, low, high) for r in members]
        successes = [r.result.success_rate for r in members]
        times = [r.train_s for r in members if r.train_s is not None]
        lines.append(
            f"{name:<9} {env_id:<33} {label:<15} {len(members):>5} "
            f"{_spread(successes):>29} {_spread(scores):>29} "
            f"{f'{statistics.fmean(times):.1f}' if times else '':>7}"
        )
    return "\n".join(lines)


def _run_indexed(
    set_name: str, index: int, plan: Plan, threads: int
) -> list[tuple[str, EvalResult, float | None]]:
    """``run_case`` in a worker process (cases hold lambdas: named by set and index, and
    their rows come back without them)."""
    torch.set_num_threads(threads)
    return [(r.policy, r.result, r.train_s) for r in run_case(CASES[set_name][index], plan)]


def run_all(sets: list[str], plan: Plan, jobs: int, threads: int, envs: set[str] | None = None) -> list[Row]:
    """Every case of ``sets`` (of ``envs`` only, when given), ``jobs`` at a time in worker
    processes (1: in this one), in order."""
    named = [
        (name, i) for name in sets for i, c in enumerate(CASES[name]) if envs is None or c.env_id in envs
    ]
    if jobs == 1:
        return [row for name, i in named for row in run_case(CASES[name][i], plan)]
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [(CASES[name][i], pool.submit(_run_indexed, name, i, plan, threads)) for name, i in named]
        return [Row(case, *row) for case, future in futures for row in future.result()]


def _json_object(text: str, what: str) -> dict[str, Any]:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise SystemExit(f"{what}: not JSON ({e})") from None
    if not isinstance(value, dict) or not all(isinstance(v, dict) for v in value.values()):
        raise SystemExit(f"{what}: must be an object of objects per family, got {text}")
    unknown = sorted(set(value) - set(FAMILIES))
    if unknown:
        raise SystemExit(f"{what}: unknown family {unknown[0]!r} (families: {', '.join(FAMILIES)})")
    return value


def make_plan(args: argparse.Namespace) -> Plan:
    """The families, options and executions the arguments ask for; SystemExit naming a bad one."""
    chosen = args.families.split(",") if args.families else list(FAMILIES)
    unknown = sorted(set(chosen) - set(FAMILIES))
    if unknown:
        raise SystemExit(f"--families: unknown family {unknown[0]!r} (families: {', '.join(FAMILIES)})")
    options = _json_object(args.family_options, "--family-options")
    families = {name: {**FAMILIES[name], **options.get(name, {})} for name in chosen}
    for name, overrides in families.items():
        try:
            TrainConfig.from_dict(overrides)
        except ValueError as e:
            raise SystemExit(f"--family-options {name}: {e}") from None
    if args.also_executed is None:
        also = dict(ALSO_EXECUTED)
    else:
        try:
            also = {k: Execution(**v) for k, v in _json_object(args.also_executed, "--also-executed").items()}
        except TypeError as e:
            raise SystemExit(f"--also-executed: {e} (fields: execute_steps, temporal_ensemble)") from None
    for name, execution in also.items():
        chunk = TrainConfig.from_dict(families.get(name, FAMILIES[name])).family_options
        try:
            execution.check(getattr(chunk, "chunk_size", getattr(chunk, "horizon", 1)))
        except ValueError as e:
            raise SystemExit(f"--also-executed {name}: {e}") from None
    seeds = tuple(int(s) for s in args.train_seeds.split(","))
    return Plan(families, {k: v for k, v in also.items() if k in families}, args.episodes, seeds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default="bimodal,pausing,unimodal", help="comma-separated sets to run")
    parser.add_argument("--families", default=None, help="comma-separated families (default: all)")
    parser.add_argument("--envs", default=None, help="comma-separated env ids: only their cases")
    parser.add_argument("--episodes", type=int, default=EVAL_EPISODES, help="evaluation episodes")
    parser.add_argument("--train-seeds", default="0", help="comma-separated training seeds (default 0)")
    parser.add_argument("--family-options", default="{}", help="JSON: config overrides per family")
    parser.add_argument("--also-executed", default=None,
                        help="JSON: a second execution per chunked family (default ALSO_EXECUTED)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    parser.add_argument("--jobs", type=int, default=1, help="cases run at once in worker processes")
    args = parser.parse_args()
    plan = make_plan(args)
    if plan.episodes < 1:
        raise SystemExit(f"--episodes: must be >= 1, got {plan.episodes}")
    sets = args.only.split(",")
    if unknown := sorted(set(sets) - set(CASES)):
        raise SystemExit(f"--only: unknown set {unknown[0]!r} (sets: {', '.join(CASES)})")
    if args.jobs < 1:
        raise SystemExit(f"--jobs: must be >= 1, got {args.jobs}")
    torch.set_num_threads(args.threads)
    started = time.perf_counter()
    envs = set(args.envs.split(",")) if args.envs else None
    rows = run_all(sets, plan, args.jobs, args.threads, envs)
    if not rows:
        raise SystemExit(f"--envs: no case of {args.only} runs in {args.envs}")
    print(
        f"Policy families in rollouts: demos on reset seeds {DEMO_SEED}..N-1, evaluation on "
        f"{plan.episodes} episodes, seeds {EVAL_SEED}..{EVAL_SEED + plan.episodes - 1}; "
        f"training seeds {', '.join(map(str, plan.train_seeds))}; torch threads {torch.get_num_threads()}"
    )
    print(
        "configs: "
        + "; ".join(f"{k} {json.dumps(v, sort_keys=True)} ({_length(v)})" for k, v in plan.families.items())
        + "; second executions: "
        + (", ".join(execution_label(k, v) for k, v in plan.also_executed.items()) or "none")
        + "; norm = (policy - random) / (demonstrator - random); success: Reacher final distance < 2 cm"
    )
    print()
    print(_fmt_table(rows))
    if len(plan.train_seeds) > 1:
        print()
        print(f"Over training seeds {', '.join(map(str, plan.train_seeds))}:")
        print(_fmt_seeds(rows))
    print()
    print(f"total wall time {time.perf_counter() - started:.1f} s")


if __name__ == "__main__":
    main()
