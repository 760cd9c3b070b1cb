"""Environment steps/s of ``evaluate`` against a naive one-env, one-observation loop, and
frames/s of the pixel envs next to their state-only envs.

Section ``state``: both roll out the same randomly initialised [256, 256] torch MLP on the
same reset seeds, with one torch thread. ``evaluate`` steps ``num_envs`` envs in lock-step
and makes one forward call per vector step; the naive loop makes one (1, obs_dim) forward
call per env step.

Section ``pixels``: the built-in expert (it acts on the privileged state, so both runs take
the same steps) rolled out by ``evaluate`` in each pixel env and in its underlying state
env, num_envs 1 and 8; frames/s = steps/s x cameras (rendering + stepping + policy), plus
the time of one render alone; the fastest of 3 runs, with its process CPU time (Mesa's
software rasteriser runs threads of its own). Run: ``python benchmarks/rollout_throughput.py [--section
state|pixels]``.
"""

from __future__ import annotations

import argparse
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
from learning.envs.experts import get_expert
from learning.envs.pixels import PIXEL_TASKS
from learning.envs.registry import action_spec, describe_env, make_env
from learning.envs.rollout import ActFn, evaluate
from learning.runtime import configure_torch

WORKLOADS = [("CartPole-v1", 3000), ("HalfCheetah-v5", 32)]
"""(env id, episodes): a random MLP ends CartPole in ~10 steps, HalfCheetah runs 1000."""
NUM_ENVS = (8, 32)
SEED = 0
PIXEL_WORKLOADS = [("bcserve/ReacherPixels-v0", 32, None), ("bcserve/InvertedPendulumPixels-v0", 8, 200)]
"""(pixel env id, episodes, max_steps): 1600 expert steps each."""
PIXEL_NUM_ENVS = (1, 8)
REPEATS = 3
"""Pixel runs are timed this many times; the fastest is reported."""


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


def best_of(fn, repeats: int = REPEATS) -> tuple[object, float, float]:
    """(value, fastest wall seconds, that run's process CPU seconds, llvmpipe's threads
    included) of ``repeats`` runs: on a shared box the fastest run is the least disturbed."""
    best = None
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        value = fn()
        run = (value, time.perf_counter() - wall, time.process_time() - cpu)
        if best is None or run[1] < best[1]:
            best = run
    assert best is not None
    return best


def render_ms(env_id: str, frames: int = 200) -> tuple[float, float]:
    """(wall, CPU) milliseconds of one ``render_frames`` call (every camera), physics left alone."""
    env = make_env(env_id)
    env.reset(seed=SEED)
    render = env.get_wrapper_attr("render_frames")
    render()
    _, wall, cpu = best_of(lambda: [render() for _ in range(frames)])
    env.close()
    return 1e3 * wall / frames, 1e3 * cpu / frames


def benchmark_pixels(env_id: str, episodes: int, max_steps: int | None) -> None:
    base_id = PIXEL_TASKS[env_id].base_id
    cameras = len(describe_env(env_id)["images"])
    wall_ms, cpu_ms = render_ms(env_id)
    print(
        f"{env_id} ({base_id} + {cameras} camera(s) 64x64): {episodes} episodes, expert policy\n"
        f"  render alone: {wall_ms:.2f} ms wall, {cpu_ms:.2f} ms CPU a step ({cameras} frame(s))"
    )
    for num_envs in PIXEL_NUM_ENVS:
        runs = {}
        for run_id in (base_id, env_id):
            expert = get_expert(run_id)
            evaluate(expert, run_id, episodes=1, max_steps=5)  # warm-up: env build, renderer
            result, wall, cpu = best_of(
                lambda e=expert, r=run_id, n=num_envs: evaluate(
                    e, r, episodes=episodes, seed=SEED, max_steps=max_steps, num_envs=n
                )
            )
            runs[run_id] = (sum(result.lengths), wall, cpu)  # type: ignore[attr-defined]
        (state_steps, state_s, _), (steps, wall, cpu) = runs[base_id], runs[env_id]
        assert state_steps == steps  # the same expert on the same physics
        print(
            f"  num_envs={num_envs}: state {state_steps / state_s:>7,.0f} steps/s | pixels "
            f"{steps / wall:>5,.0f} steps/s = {cameras * steps / wall:>5,.0f} frames/s "
            f"({steps} steps, {wall:5.2f} s wall, {1e3 * cpu / steps:.2f} ms CPU a step)"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--section", choices=("all", "state", "pixels"), default="all")
    section = parser.parse_args().section
    configure_torch(1)
    if section in ("all", "state"):
        print(f"rollout throughput: MLP [256, 256], torch threads {torch.get_num_threads()}")
        for env_id, episodes in WORKLOADS:
            benchmark(env_id, episodes)
    if section in ("all", "pixels"):
        print(f"pixel envs: MUJOCO_GL={os.environ.get('MUJOCO_GL')}, rendered headless")
        for env_id, episodes, max_steps in PIXEL_WORKLOADS:
            benchmark_pixels(env_id, episodes, max_steps)


if __name__ == "__main__":
    main()
