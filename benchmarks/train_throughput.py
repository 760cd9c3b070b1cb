"""Training throughput of ``learning.algos.bc.train_bc`` against the textbook PyTorch loop.

Run: ``python benchmarks/train_throughput.py [--threads 1] [--epochs 2] [--repeats 3]``.

Two configurations on the same kind of synthetic data (100k transitions, 100 episodes):
small (obs 4, 2 discrete actions, [64, 64]) and standard (obs 17, 6 continuous actions,
[256, 256]), batch 256. Printed per configuration:
- samples/s of the engine (whole ``train_bc`` wall time: preparation, training, validation)
  and of a naive reference (per-item ``Dataset``, shuffling ``DataLoader``, ``nn.Sequential``,
  ``torch.optim.Adam``, ``loss.item()`` every batch), and their ratio;
- wall time of a 5-member ensemble divided by one member's (same data, same epochs);
- the share of this CPU's fp32 matmul throughput (a large square matmul, measured here with
  the same thread count) that a training step reaches, counting 3x the forward FLOPs.
Every figure is the best of ``--repeats`` runs: the machine may be shared.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from itertools import pairwise

import numpy as np
import torch
from torch import nn

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from learning.algos.bc import train_bc
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.train.config import TrainConfig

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
    assert demos.actions is not None
    obs, actions = torch.from_numpy(demos.observations), torch.from_numpy(demos.actions)
    dims = [case.obs_dim, *case.hidden]
    layers: list[nn.Module] = []
    for fan_in, fan_out in pairwise(dims):
        layers += [nn.Linear(fan_in, fan_out), nn.ReLU()]
    model = nn.Sequential(*layers, nn.Linear(dims[-1], case.act_dim))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    loss_fn = nn.CrossEntropyLoss() if case.discrete else nn.MSELoss()
    loader = torch.utils.data.DataLoader(ItemDataset(obs, actions), batch_size=BATCH, shuffle=True)
    started, seen, total = time.perf_counter(), 0, 0.0
    for x, y in loader:
        optimizer.zero_grad()
        loss = loss_fn(model(x), y)
        loss.backward()
        optimizer.step()
        total += loss.item()
        seen += len(x)
    return seen / (time.perf_counter() - started)


# ------------------------------------------------------------------------------ engine


def engine_run(case: Case, demos: Demonstrations, epochs: int, members: int) -> tuple[float, int, float]:
    """(wall seconds of train_bc, training samples, best epoch's step-only samples/s)."""
    config = TrainConfig(
        hidden_dims=case.hidden, batch_size=BATCH, epochs=epochs, ensemble_size=members, lr=1e-3
    )
    started = time.perf_counter()
    result = train_bc(config, demos)
    wall = time.perf_counter() - started
    return wall, result.steps * BATCH, max(h["samples_per_s"] for h in result.history)


def matmul_gflops(size: int = 2048, reps: int = 3) -> float:
    a, b = torch.randn(size, size), torch.randn(size, size)
    a @ b
    best = min(_timed(lambda: a @ b) for _ in range(reps))
    return 2 * size**3 / best / 1e9


def _timed(fn) -> float:
    started = time.perf_counter()
    fn()
    return time.perf_counter() - started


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
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"torch {torch.__version__}, threads {torch.get_num_threads()}, "
        f"{TRANSITIONS} transitions, batch {BATCH}, engine epochs {args.epochs}, "
        f"best of {args.repeats}"
    )
    peaks = [matmul_gflops()]
    results = []
    for case in CASES:
        demos = make_demos(case)
        naive, runs1, runs5 = [], [], []
        for _ in range(args.repeats):  # interleaved, so a busy spell hits every figure alike
            naive.append(naive_samples_per_s(case, demos))
            runs1.append(engine_run(case, demos, args.epochs, 1))
            runs5.append(engine_run(case, demos, args.epochs, 5))
            peaks.append(matmul_gflops())
        results.append((case, max(naive), runs1, runs5))
    peak = max(peaks)
    print(f"fp32 matmul 2048^3: {peak:.1f} GFLOP/s (best of {len(peaks)} measurements)")
    for result in results:
        report(*result, peak)


def report(case: Case, naive: float, runs1: list, runs5: list, peak: float) -> None:
    wall1, samples, _ = min(runs1)
    wall5 = min(r[0] for r in runs5)
    engine = samples / wall1
    step_rate = max(r[2] for r in runs1)  # samples/s of the gradient steps alone
    achieved = step_flops(case) * step_rate / BATCH / 1e9
    kind = "discrete" if case.discrete else "continuous"
    print(f"\n[{case.name}] obs {case.obs_dim}, {case.act_dim} {kind} actions, hidden {list(case.hidden)}")
    print(f"  naive reference   : {naive:12,.0f} samples/s")
    print(f"  engine (train_bc) : {engine:12,.0f} samples/s   ratio {engine / naive:.2f}x")
    print(f"  engine steps only : {step_rate:12,.0f} samples/s   ratio {step_rate / naive:.2f}x")
    print(f"  5-member ensemble : {wall5:.2f} s vs 1 member {wall1:.2f} s   ratio {wall5 / wall1:.2f}x")
    print(f"  training step     : {achieved:.1f} GFLOP/s = {achieved / peak:.0%} of matmul")


if __name__ == "__main__":
    main()
