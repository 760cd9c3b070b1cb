"""Environment steps/s of ``evaluate`` against a naive one-env, one-observation loop.

Both roll out the same randomly initialised [256, 256] torch MLP on the same reset seeds,
with one torch thread. ``evaluate`` steps ``num_envs`` envs in lock-step and makes one
forward call per vector step; the naive loop makes one (1, obs_dim) forward call per
env step. Run: ``python benchmarks/rollout_throughput.py``.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

import numpy as np
import torch
from torch import nn

from learning.data.demonstrations import ActionSpec
from learning.envs.registry import action_spec, describe_env, make_env
from learning.envs.rollout import ActFn, evaluate
from learning.runtime import configure_torch

WORKLOADS = [("CartPole-v1", 3000), ("HalfCheetah-v5", 32)]
"""(env id, episodes): a random MLP ends CartPole in ~10 steps, HalfCheetah runs 1000."""
NUM_ENVS = (8, 32)
SEED = 0


def mlp(obs_dim: int, out_dim: int) -> nn.Module:
    torch.manual_seed(SEED)
    return nn.Sequential(
        nn.Linear(obs_dim, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, out_dim)
    ).eval()


def to_actions(out: torch.Tensor, spec: ActionSpec) -> np.ndarray:
    """Network outputs (B, out_dim) -> (B,) int64 ids or (B, act_dim) float32 in the box."""
    if spec.type == "discrete":
        return out.argmax(dim=1).numpy()
    assert spec.high is not None
    return (torch.tanh(out) * torch.tensor(spec.high)).numpy()


def batched_act(net: nn.Module, spec: ActionSpec) -> ActFn:
    def act(obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return to_actions(net(torch.from_numpy(obs)), spec)  # obs (B, obs_dim)

    return act


def naive_steps(net: nn.Module, env_id: str, spec: ActionSpec, episodes: int) -> int:
    """One env, one forward call per step with a (1, obs_dim) tensor; returns steps taken."""
    env = make_env(env_id)
    steps = 0
    for i in range(episodes):
        obs, _ = env.reset(seed=SEED + i)
        done = False
        while not done:
            with torch.inference_mode():
                out = net(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))  # (1, out)
            action = to_actions(out, spec)[0]
            obs, _, terminated, truncated, _ = env.step(action)
            steps += 1
            done = terminated or truncated
    env.close()
    return steps


def timed(fn):
    start = time.perf_counter()
    value = fn()
    return value, time.perf_counter() - start


def benchmark(env_id: str, episodes: int) -> None:
    spec = action_spec(env_id)
    out_dim = spec.num_actions if spec.type == "discrete" else spec.dim
    net = mlp(describe_env(env_id)["observation"]["dim"], int(out_dim or 0))
    evaluate(batched_act(net, spec), env_id, episodes=2)  # warm-up: env build, torch
    steps, seconds = timed(lambda: naive_steps(net, env_id, spec, episodes))
    naive_rate = steps / seconds
    print(
        f"{env_id}: {episodes} episodes\n"
        f"  naive loop (1 env, 1 obs/forward): {steps:>7} steps "
        f"{seconds:6.2f} s {naive_rate:>9,.0f} steps/s"
    )
    for num_envs in NUM_ENVS:
        act = batched_act(net, spec)
        result, seconds = timed(
            lambda act=act, n=num_envs: evaluate(act, env_id, episodes=episodes, num_envs=n)
        )
        steps = sum(result.lengths)
        rate = steps / seconds
        print(
            f"  evaluate num_envs={num_envs:<2}:              {steps:>7} steps "
            f"{seconds:6.2f} s {rate:>9,.0f} steps/s  {rate / naive_rate:4.1f}x naive"
        )


def main() -> None:
    configure_torch(1)
    print(f"rollout throughput: MLP [256, 256], torch threads {torch.get_num_threads()}")
    for env_id, episodes in WORKLOADS:
        benchmark(env_id, episodes)


if __name__ == "__main__":
    main()
