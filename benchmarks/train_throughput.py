"""Training throughput of ``learning.algos.bc.train_bc`` against the textbook PyTorch loop.

Run: ``python benchmarks/train_throughput.py [--threads 1] [--epochs 2] [--repeats 3]``.

Two configurations on the same kind of synthetic data (100k transitions, 100 episodes):
small (obs 4, 2 discrete actions, [64, 64]) and standard (obs 17, 6 continuous actions,
[256, 256]), batch 256. Printed per configuration, for 1 and 5 members:
- samples/s (member-samples/s for the ensemble: every member trains on its own batch) of
  four loops, each the whole wall time of preparation, training and validation:
  the naive reference (per-item ``Dataset``, shuffling ``DataLoader``, ``nn.Sequential``,
  ``torch.optim.Adam``, ``loss.item()`` every batch; one member), the engine's loop with
  a plain-autograd step (``engine_references.train_plain_autograd``), the previous engine
  (frozen copy of the pre-autograd ``_Trainer``, ``engine_references.train_previous``) and
  the new loop (``train_bc``); ratios to the naive loop and new/previous;
- one AdamW step on the network's parameters: ``learning.train.optim.FusedAdamW`` (the
  fused kernel called directly) against ``torch.optim.AdamW(fused=True)`` (step + zero_grad);
- what autograd itself costs a step (``autograd_machinery_us``: the loop's apply, backward
  and grad reset around an empty kernel of the same parameters), next to the time that
  "within 10% of the previous engine" leaves over the previous engine's step;
- the share of this CPU's fp32 matmul throughput (a large square matmul, measured here with
  the same thread count) that a training step reaches, counting 3x the forward FLOPs.
Every figure is the best of ``--repeats`` interleaved runs: the machine may be shared.
``--clock thread`` times every loop (naive included: its ``DataLoader`` runs in this thread)
in this thread's CPU time instead of wall time, so that another process taking the core does
not count: at load 10-13 on this 2-core box, two concurrent wall-time runs put the same
standard-config loop at 0.93x and 1.58x the previous engine.

Real data (``--section real``, also run by default): the demonstration files users upload,
collected from the built-in experts: 10 CartPole-v1 episodes (discrete, 5000 transitions),
10 InvertedPendulum-v5 and 20 Pendulum-v1 episodes (continuous, narrow LQR data), the
standard preset (batch 256, [256, 256], validation every epoch) trained to convergence
(``--real-steps``, 2000 gradient steps). The naive loop takes as many steps on the same
transitions. Each runs with subnormal floats kept (torch's default: "before") and flushed
(what every bcserve process sets, ``learning.runtime.configure_torch``: "after"). Printed:
wall times and the engine's ratio to the naive loop with default settings (targets: >= 5x
discrete, >= 3x continuous); the per-epoch overhead (wall time minus the gradient steps'
time, over the epochs: data preparation, validation and bookkeeping); and per-epoch step
throughput, whose slowest epoch should take at most 1.5x the first's time - as wall time
(what a user waits; on a shared machine one epoch of tens of ms can lose its core to another
process) and as this thread's CPU time per whole epoch (what subnormals would slow down; it
leaves out the time the scheduler gave other processes).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from dataclasses import dataclass
from itertools import pairwise

import numpy as np
import torch
from torch import nn

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from benchmarks.engine_references import train_plain_autograd, train_previous
from learning.algos.bc import train_bc
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.envs.experts import get_expert
from learning.envs.rollout import collect
from learning.private_torch import apply, backward
from learning.runtime import configure_torch
from learning.train.config import TrainConfig
from learning.train.optim import FusedAdamW

CLOCKS = {"wall": time.perf_counter, "thread": time.thread_time}
_clock = [time.perf_counter]


def clock() -> float:
    """Seconds on the clock ``--clock`` chose: wall time, or this thread's CPU time."""
    return _clock[0]()


TRANSITIONS = 100_000
EPISODES = 100
BATCH = 256


@dataclass(frozen=True)
class Case:
    name: str
    obs_dim: int
    act_dim: int  # number of discrete actions, or continuous action dimension
    discrete: bool
    hidden: tuple[int, ...]


CASES = (
    Case("small", 4, 2, True, (64, 64)),
    Case("standard", 17, 6, False, (256, 256)),
)


def make_demos(case: Case, seed: int = 0) -> Demonstrations:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(TRANSITIONS, case.obs_dim)).astype(np.float32)
    teacher = rng.normal(size=(case.obs_dim, case.act_dim)).astype(np.float32)
    episode_ids = np.repeat(np.arange(EPISODES), TRANSITIONS // EPISODES)
    if case.discrete:
        actions = (obs @ teacher).argmax(axis=1).astype(np.int64)
        spec = ActionSpec("discrete", dim=1, num_actions=case.act_dim)
    else:
        actions = np.tanh(obs @ teacher).astype(np.float32)
        spec = ActionSpec(
            "continuous", dim=case.act_dim, low=[-1.0] * case.act_dim, high=[1.0] * case.act_dim
        )
    return Demonstrations(observations=obs, actions=actions, episode_ids=episode_ids, action_spec=spec)


# ------------------------------------------------------------------- the naive reference


class ItemDataset(torch.utils.data.Dataset):
    """The textbook per-item dataset."""

    def __init__(self, obs: torch.Tensor, actions: torch.Tensor) -> None:
        self.obs, self.actions = obs, actions

    def __len__(self) -> int:
        return len(self.obs)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self.obs[i], self.actions[i]


def naive_samples_per_s(case: Case, demos: Demonstrations) -> float:
    """One epoch of the textbook loop over all transitions."""
    samples, seconds = naive_train(demos, case.hidden, steps=None)
    return samples / seconds


def naive_train(demos: Demonstrations, hidden: tuple[int, ...], steps: int | None) -> tuple[int, float]:
    """(samples, seconds) of the textbook loop: ``steps`` batches (reshuffled each epoch), or one epoch."""
    assert demos.actions is not None
    discrete = demos.action_spec.type == "discrete"
    obs, actions = torch.from_numpy(demos.observations), torch.from_numpy(demos.actions)
    out = demos.action_spec.num_actions if discrete else actions.shape[1]
    dims = [obs.shape[1], *hidden]
    layers: list[nn.Module] = []
    for fan_in, fan_out in pairwise(dims):
        layers += [nn.Linear(fan_in, fan_out), nn.ReLU()]
    model = nn.Sequential(*layers, nn.Linear(dims[-1], out))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    loss_fn = nn.CrossEntropyLoss() if discrete else nn.MSELoss()
    loader = torch.utils.data.DataLoader(ItemDataset(obs, actions), batch_size=BATCH, shuffle=True)
    started, seen, taken, total = clock(), 0, 0, 0.0
    while steps is None or taken < steps:
        for x, y in loader:
            optimizer.zero_grad()
            loss = loss_fn(model(x), y)
            loss.backward()
            optimizer.step()
            total += loss.item()
            seen += len(x)
            taken += 1
            if steps is not None and taken == steps:
                break
        if steps is None:
            break
    return seen, clock() - started


# ------------------------------------------------------------------------------ engine


LOOPS = ("plain autograd", "previous engine", "new loop")


def engine_run(
    loop: str, case: Case, demos: Demonstrations, epochs: int, members: int
) -> tuple[float, int, float]:
    """(wall seconds, member-samples trained, best epoch's step-only samples/s) of one loop."""
    config = TrainConfig(
        hidden_dims=case.hidden, batch_size=BATCH, epochs=epochs, ensemble_size=members, lr=1e-3
    )
    started = clock()
    if loop == "new loop":
        result = train_bc(config, demos)
        steps, rates = result.steps, [h["samples_per_s"] for h in result.history]
    else:
        steps, rates = (train_plain_autograd if loop == "plain autograd" else train_previous)(config, demos)
    wall = clock() - started
    return wall, steps * BATCH * members, max(rates)


def case_parameters(case: Case, members: int) -> list[torch.Tensor]:
    """Zero tensors shaped like the case's ``EnsembleMLP`` weights and biases, requiring grad."""
    dims = [case.obs_dim, *case.hidden, case.act_dim]
    params = [torch.zeros(members, i, o, requires_grad=True) for i, o in pairwise(dims)]
    return params + [torch.zeros(members, 1, o, requires_grad=True) for o in dims[1:]]


def optimizer_step_us(case: Case, members: int, fused_direct: bool, reps: int = 200) -> float:
    """Microseconds per AdamW step (and grad reset) on the case's network parameters."""
    params = case_parameters(case, members)
    grads = [torch.randn_like(p) for p in params]
    if fused_direct:
        optimizer = FusedAdamW(params, lr=1e-3, weight_decay=0.0)
        step = optimizer.step
    else:
        torch_optimizer = torch.optim.AdamW(params, lr=1e-3, fused=True)

        def step() -> None:
            torch_optimizer.step()
            torch_optimizer.zero_grad()

    best = math.inf
    for _ in range(5):
        started = clock()
        for _ in range(reps):
            for p, g in zip(params, grads, strict=True):
                p.grad = g
            step()
        best = min(best, (clock() - started) / reps)
    return best * 1e6


class _EmptyKernel(torch.autograd.Function):
    """An autograd node of the MLP kernel's shape with no work in it: forward sums x,
    backward hands back fresh (uninitialised) gradients for every parameter."""

    @staticmethod
    def forward(ctx, x, *params):  # type: ignore[no-untyped-def, override]
        ctx.set_materialize_grads(False)
        ctx.shapes = [p.shape for p in params]
        return x.sum()

    @staticmethod
    def backward(ctx, grad):  # type: ignore[no-untyped-def, override]
        return (None, *(torch.empty(shape) for shape in ctx.shapes))


def autograd_machinery_us(case: Case, members: int, reps: int = 500) -> float:
    """Microseconds a step that autograd itself costs, whatever the kernel does.

    ``private_torch.apply`` + ``private_torch.backward`` + the grad reset on the case's
    parameters with an empty kernel, minus the same tensor work done without autograd:
    the least any autograd loop pays per step over a loop with no autograd (the previous
    engine).
    """
    params = case_parameters(case, members)
    x, seed = torch.zeros(members, BATCH, case.obs_dim), torch.ones(())

    def with_autograd() -> None:
        backward(apply(_EmptyKernel, x, *params), seed)
        for p in params:
            p.grad = None

    def without() -> None:
        x.sum()
        for p in params:
            torch.empty(p.shape)

    def per_step(fn) -> float:  # type: ignore[no-untyped-def]
        best = math.inf
        for _ in range(5):
            started = clock()
            for _ in range(reps):
                fn()
            best = min(best, (clock() - started) / reps)
        return best

    return (per_step(with_autograd) - per_step(without)) * 1e6


def matmul_gflops(size: int = 2048, reps: int = 3) -> float:
    a, b = torch.randn(size, size), torch.randn(size, size)
    a @ b
    best = min(_timed(lambda: a @ b) for _ in range(reps))
    return 2 * size**3 / best / 1e9


def _timed(fn) -> float:
    started = clock()
    fn()
    return clock() - started


def step_flops(case: Case) -> float:
    """Forward + backward FLOPs of one member's training step, taken as 3x the forward."""
    dims = [case.obs_dim, *case.hidden, case.act_dim]
    forward = sum(2 * BATCH * i * o for i, o in pairwise(dims))
    return 3.0 * forward


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--epochs", type=int, default=3, help="engine epochs per run")
    parser.add_argument("--repeats", type=int, default=3, help="runs per figure, best kept")
    parser.add_argument("--section", choices=("all", "synthetic", "real"), default="all")
    parser.add_argument("--real-steps", type=int, default=2000, help="gradient steps on real data")
    parser.add_argument(
        "--clock", choices=tuple(CLOCKS), default="wall",
        help="what the loops' seconds are: wall time (default), or this thread's CPU time (a shared box)",
    )
    args = parser.parse_args()
    _clock[0] = CLOCKS[args.clock]
    configure_torch(args.threads)
    print(
        f"torch {torch.__version__}, threads {torch.get_num_threads()}, "
        f"{TRANSITIONS} transitions, batch {BATCH}, engine epochs {args.epochs}, "
        f"best of {args.repeats}, clock {args.clock}"
        + (" (the loops' own per-epoch samples/s, 'steps only' and overhead stay wall time)"
           if args.clock == "thread" else "")
    )
    if args.section in ("all", "synthetic"):
        synthetic(args)
    if args.section in ("all", "real"):
        real_data(args.real_steps)


def synthetic(args: argparse.Namespace) -> None:
    peaks = [matmul_gflops()]
    results = []
    for case in CASES:
        demos = make_demos(case)
        naive: list[float] = []
        runs: dict[tuple[str, int], list] = {(loop, m): [] for loop in LOOPS for m in (1, 5)}
        for _ in range(args.repeats):  # interleaved, so a busy spell hits every figure alike
            naive.append(naive_samples_per_s(case, demos))
            for (loop, members), found in runs.items():
                found.append(engine_run(loop, case, demos, args.epochs, members))
            peaks.append(matmul_gflops())
        adam = {m: (optimizer_step_us(case, m, True), optimizer_step_us(case, m, False)) for m in (1, 5)}
        machinery = {m: autograd_machinery_us(case, m) for m in (1, 5)}
        results.append((case, max(naive), runs, adam, machinery))
    peak = max(peaks)
    print(f"fp32 matmul 2048^3: {peak:.1f} GFLOP/s (best of {len(peaks)} measurements)")
    for result in results:
        report(*result, peak)


def report(case: Case, naive: float, runs: dict, adam: dict, machinery: dict, peak: float) -> None:
    kind = "discrete" if case.discrete else "continuous"
    print(f"\n[{case.name}] obs {case.obs_dim}, {case.act_dim} {kind} actions, hidden {list(case.hidden)}")
    print(f"  naive reference (1 member)  : {naive:12,.0f} samples/s")
    for members in (1, 5):
        rate = {}
        for loop in LOOPS:
            wall, samples, _ = min(runs[loop, members])
            rate[loop] = samples / wall
            print(
                f"  {loop:15s} {members} member{'s' if members > 1 else ' '}: {rate[loop]:12,.0f} samples/s"
                f"   {rate[loop] / naive:.2f}x naive   ({wall:.2f} s)"
            )
        ratio = rate["new loop"] / rate["previous engine"]
        print(f"  new loop / previous engine, {members} member(s): {ratio:.2f}")
    for members, (direct, torch_adamw) in adam.items():
        print(
            f"  AdamW step, {members} member(s): FusedAdamW {direct:.0f} us, "
            f"torch.optim.AdamW(fused=True) {torch_adamw:.0f} us"
        )
    for members, autograd_us in machinery.items():
        previous_step = BATCH / max(r[2] for r in runs["previous engine", members]) * 1e6  # per member
        print(
            f"  autograd machinery, {members} member(s): {autograd_us:.0f} us a step (empty kernel);"
            f" 10% of the previous engine's {previous_step:.0f} us step allows {previous_step / 9:.0f} us"
        )
    step_rate = max(r[2] for r in runs["new loop", 1])  # samples/s of the gradient steps alone
    achieved = step_flops(case) * step_rate / BATCH / 1e9
    print(
        f"  new loop steps only: {step_rate:12,.0f} samples/s = {achieved:.1f} GFLOP/s"
        f" = {achieved / peak:.0%} of matmul"
    )


# ---------------------------------------------------------------------------- real data

REAL_CASES = (("CartPole-v1", 10), ("InvertedPendulum-v5", 10), ("Pendulum-v1", 20))
REAL_HIDDEN = (256, 256)
TARGETS = {"discrete": 5.0, "continuous": 3.0}
SAG_LIMIT = 1.5


def real_data(steps: int) -> None:
    """Expert demos of the sizes users upload, ``steps`` gradient steps, before/after flushing."""
    print(f"\n== real data: {steps} gradient steps, batch {BATCH}, hidden {list(REAL_HIDDEN)}, "
          "standard preset (validation every epoch)")
    try:
        for env_id, episodes in REAL_CASES:
            demos = collect(get_expert(env_id), env_id, episodes=episodes, seed=0)
            kind = demos.action_spec.type
            print(f"\n[{env_id}] {episodes} expert episodes, {demos.num_transitions} transitions, {kind}")
            runs = {}
            for flushed in (False, True):  # before / after: the same data, config and seed
                torch.set_flush_denormal(flushed)
                runs[flushed] = (naive_train(demos, REAL_HIDDEN, steps)[1], real_engine_run(demos, steps))
            report_real(kind, runs)
    finally:
        torch.set_flush_denormal(True)


def real_engine_run(demos: Demonstrations, steps: int) -> tuple[float, list[dict], list[float]]:
    """(wall seconds of the whole train_bc call, its per-epoch history, CPU seconds per epoch).

    The CPU seconds are this thread's (``time.thread_time``) between consecutive ``on_epoch``
    calls: a whole epoch (steps, validation, bookkeeping) without the time the scheduler gave
    other processes; the first entry is None (it would include the data preparation).
    """
    config = TrainConfig(hidden_dims=REAL_HIDDEN, batch_size=BATCH, max_steps=steps)
    marks: list[float] = []
    started = clock()
    result = train_bc(config, demos, on_epoch=lambda *_: marks.append(time.thread_time()))
    wall = clock() - started
    return wall, result.history, [b - a for a, b in pairwise(marks)]


def report_real(kind: str, runs: dict[bool, tuple[float, tuple[float, list[dict], list[float]]]]) -> None:
    naive_default = runs[False][0]  # the textbook loop as a user runs it: torch's defaults
    for flushed, (naive, (wall, history, cpu)) in runs.items():
        label = "after (flushed)" if flushed else "before (kept)  "
        ratio = naive_default / wall
        verdict = f"target >= {TARGETS[kind]:.0f}x: {'met' if ratio >= TARGETS[kind] else 'NOT met'}"
        print(f"  subnormals {label}: engine {wall:6.2f} s, naive {naive:6.2f} s; "
              f"engine vs naive-default {ratio:5.2f}x ({verdict}), vs naive same setting "
              f"{naive / wall:5.2f}x")
        rates = [h["samples_per_s"] for h in history]
        steps = [b["step"] - a for a, b in zip([0] + [h["step"] for h in history], history, strict=False)]
        step_s = sum(n * BATCH / r for n, r in zip(steps, rates, strict=True))
        overhead = (wall - step_s) / len(history)
        sag = rates[0] / min(rates)
        if _clock[0] is time.perf_counter:
            print(f"      {len(history)} epochs of ~{steps[0]} steps; "
                  f"per-epoch overhead {overhead * 1e3:6.2f} ms "
                  f"({(wall - step_s) / wall:4.0%} of wall: preparation, validation, bookkeeping)")
        else:  # the loop's step times are wall time: no overhead from CPU seconds
            print(f"      {len(history)} epochs of ~{steps[0]} steps; per-epoch overhead: --clock wall only")
        print(f"      epoch step throughput: first {rates[0]:,.0f}, slowest {min(rates):,.0f}, last "
              f"{rates[-1]:,.0f} samples/s; slowest epoch {sag:.2f}x the first's time "
              f"(limit {SAG_LIMIT}x: {'met' if sag <= SAG_LIMIT else 'NOT met'})")
        full = [(c, n) for c, n in zip(cpu, steps[1:], strict=True) if n == steps[0]]  # epochs 2.., full ones
        if full:
            per_step = [c / n for c, n in full]
            cpu_sag = max(per_step) / per_step[0]
            print(f"      epoch CPU time (thread time, whole epoch, epochs 2-{len(full) + 1}): first "
                  f"{per_step[0] * 1e3:.2f} ms/step, slowest {max(per_step) * 1e3:.2f}, median "
                  f"{sorted(per_step)[len(per_step) // 2] * 1e3:.2f}; slowest {cpu_sag:.2f}x the first "
                  f"(limit {SAG_LIMIT}x: {'met' if cpu_sag <= SAG_LIMIT else 'NOT met'})")


if __name__ == "__main__":
    main()
