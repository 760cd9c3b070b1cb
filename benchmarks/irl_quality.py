"""Inverse RL from two demonstrations, with the service's defaults, in real rollouts.

Run: ``python benchmarks/irl_quality.py [--only quality,ranking,rl,speed] [--envs Pendulum-v1,...]
[--episodes 20] [--threads 1] [--eval-every 5]``

- ``quality``: per env, 2 demonstrations of the built-in expert (reset seeds 0, 1); BC with
  the defaults (``TrainConfig()``) and AIRL with the defaults (``AdversarialOptions()``) on
  them; each evaluated on ``--episodes`` episodes from reset seed 1000 on. Printed: mean
  return, success rate, normalised score (policy - random) / (demonstrations - random), env
  steps and training wall time; for AIRL also the wall time and env steps at which it first
  reached 0.9 normalised (checked every ``--eval-every`` rounds on 10 episodes; the checks'
  own time is not counted).
- ``ranking``: the Pendulum AIRL reward's episode sums for expert-plus-noise policies of
  graded quality (the expert's action plus Gaussian noise of std sigma x the action range,
  10 episodes each) against their true returns: Spearman rank correlation.
- ``rl``: a fresh SAC policy trained by ``rl`` on the Pendulum AIRL reward alone (defaults),
  evaluated like the others.
- ``speed``: env steps/s of the AIRL loop against the same SAC on the true reward (and
  stable-baselines3's SAC with the same sizes, if installed), 4000 learning steps each after
  the random steps, interleaved a round (1000 steps) at a time so that all see the same load.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from typing import Any

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from learning.algos.airl import AdversarialOptions, train_adversarial
from learning.algos.bc import train_bc
from learning.algos.jobs import RunInputs
from learning.algos.rl import RlOptions, train_rl
from learning.data.demonstrations import Demonstrations
from learning.envs.experts import get_expert
from learning.envs.registry import action_spec
from learning.envs.rollout import collect, evaluate, normalized_score, random_baseline
from learning.irl.loop import AdversarialLoop
from learning.irl.reward import LearnedReward, RewardSpec
from learning.train.config import TrainConfig

DEMO_EPISODES = 2
EVAL_SEED = 1000
ENVS = ("Pendulum-v1", "InvertedDoublePendulum-v5")
NOISE_LEVELS = (0.0, 0.05, 0.1, 0.2, 0.4, 0.8)
"""Std of the Gaussian noise added to the expert's actions, in units of the action range."""


def demonstrations(env_id: str) -> Demonstrations:
    return collect(get_expert(env_id), env_id, episodes=DEMO_EPISODES, seed=0)


def demo_return(demos: Demonstrations) -> float:
    assert demos.rewards is not None
    return float(np.mean([demos.rewards[s].sum() for s in demos.episode_slices()]))


class Scorer:
    """Evaluations of policies in one env against its random baseline and the demonstrations."""

    def __init__(self, env_id: str, demos: Demonstrations, episodes: int) -> None:
        self.env_id, self.episodes = env_id, episodes
        self.expert = demo_return(demos)
        self.random = random_baseline(env_id, episodes=episodes, seed=EVAL_SEED).mean_return

    def __call__(self, policy: Any, episodes: int | None = None) -> dict[str, float]:
        result = evaluate(lambda o: policy.predict(o).actions, self.env_id,
                          episodes=episodes or self.episodes, seed=EVAL_SEED)
        return {
            "return": result.mean_return,
            "std": result.std_return,
            "success": float("nan") if result.success_rate is None else result.success_rate,
            "normalised": normalized_score(result.mean_return, self.random, self.expert) or 0.0,
        }


HEADER = "| algo | env | return +- std | success | norm | env steps | wall s |"


def row(name: str, env_id: str, figures: dict[str, float], steps: int, wall: float, extra: str = "") -> None:
    print(
        f"| {name:<5} | {env_id:<26} | {figures['return']:9.1f} +- {figures['std']:7.1f} | "
        f"{figures['success']:7.2f} | {figures['normalised']:6.3f} | {steps!s:>9} | {wall:7.0f} | {extra}",
        flush=True,
    )


def airl_run(env_id: str, demos: Demonstrations, score: Scorer, eval_every: int) -> tuple[Any, float, str]:
    """AIRL with the defaults; the wall time (checks excluded) and env steps to 0.9."""
    options, config = AdversarialOptions(), TrainConfig()
    spent, first = 0.0, None
    start = time.perf_counter()

    def watch(loop: AdversarialLoop) -> None:
        nonlocal spent, first
        if first is not None or loop.state.rounds % eval_every:
            return
        t = time.perf_counter()
        figures = score(loop.sac.to_policy(), episodes=10)
        spent += time.perf_counter() - t
        if figures["normalised"] >= 0.9:
            first = (loop.state.env_steps, t - start - spent + (time.perf_counter() - t))

    inputs = RunInputs(config=config, options=options, demos=demos, env_id=env_id)
    result = train_adversarial("airl", inputs, on_round=watch)
    wall = time.perf_counter() - start - spent
    reached = "not reached" if first is None else f"0.9 at {first[0]} env steps, {first[1]:.0f} s"
    return result, wall, reached


def quality(envs: list[str], episodes: int, eval_every: int) -> dict[str, Any]:
    print("\n## quality: 2 demonstrations, defaults\n")
    print(HEADER + " to 0.9")
    print("|---|---|---|---|---|---|---|---|")
    rewards: dict[str, Any] = {}
    for env_id in envs:
        demos = demonstrations(env_id)
        score = Scorer(env_id, demos, episodes)
        t = time.perf_counter()
        bc = train_bc(TrainConfig(), demos)
        row("bc", env_id, score(bc.policy), 0, time.perf_counter() - t)
        result, wall, reached = airl_run(env_id, demos, score, eval_every)
        row("airl", env_id, score(result.policy), result.steps, wall, reached)
        rewards[env_id] = (result.reward, demos, score)
    return rewards


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    def ranks(x: np.ndarray) -> np.ndarray:
        order = np.argsort(x, kind="stable")
        r = np.empty(len(x))
        r[order] = np.arange(len(x))
        for value in np.unique(x):  # ties share their mean rank
            r[x == value] = r[x == value].mean()
        return r

    ra, rb = ranks(np.asarray(a, float)), ranks(np.asarray(b, float))
    return float(np.corrcoef(ra, rb)[0, 1])


def ranking(env_id: str, reward: LearnedReward) -> None:
    print(f"\n## ranking: the learned reward of {env_id} on expert-plus-noise policies\n")
    expert, spec = get_expert(env_id), action_spec(env_id)
    low, high = np.asarray(spec.low), np.asarray(spec.high)
    true, learned = [], []
    print("| noise sigma | true return | learned return |")
    print("|---|---|---|")
    for sigma in NOISE_LEVELS:
        rng = np.random.default_rng([7, int(sigma * 1000)])

        def noisy(obs: np.ndarray, sigma: float = sigma, rng: np.random.Generator = rng) -> np.ndarray:
            a = expert(obs) + rng.normal(0, sigma * (high - low), size=(len(obs), len(low)))
            return np.clip(a, low, high).astype(np.float32)

        demos = collect(noisy, env_id, episodes=10, seed=EVAL_SEED)
        sums = reward.score(demos.observations, demos.actions)["rewards"]
        per_episode = [float(sums[s].sum()) for s in demos.episode_slices()]
        true.append(demo_return(demos))
        learned.append(float(np.mean(per_episode)))
        print(f"| {sigma:.2f} | {true[-1]:.1f} | {learned[-1]:.2f} |")
    print(f"\nSpearman rank correlation (learned vs true): {spearman(np.array(true), np.array(learned)):.3f}")


def rl_on(env_id: str, reward: LearnedReward, score: Scorer) -> None:
    print(f"\n## rl on the learned reward of {env_id} alone, defaults\n")
    t = time.perf_counter()
    result = train_rl(RunInputs(config=TrainConfig(), options=RlOptions(), env_id=env_id, reward=reward))
    figures = score(result.policy)
    print(HEADER)
    print("|---|---|---|---|---|---|---|")
    row("rl", env_id, figures, result.steps, time.perf_counter() - t)


def speed(env_id: str, chunks: int = 4) -> None:
    """Interleaved: each learner takes one round (``round_steps``) in turn, ``chunks`` times, so
    all of them see the same machine load (it changes by the minute here). A chunk is a whole
    round because a ``run`` that stops mid-round ends a round there, with its discriminator
    updates: chunks of 750 steps trained the discriminator 6 times in 3000 steps, not 3."""
    print(f"\n## speed: env steps/s in {env_id}, AIRL loop vs SAC on the true reward (interleaved)\n")
    demos = demonstrations(env_id)
    settings = AdversarialOptions().loop_settings(TrainConfig())
    chunk_steps = settings.round_steps
    spec = RewardSpec(kind="airl", observation_dim=demos.observations.shape[1], action=action_spec(env_id))
    runners: dict[str, Any] = {}
    for source in ("env", "discriminator"):
        loop = AdversarialLoop(env_id, settings, source=source, demos=demos, reward_spec=spec)
        runners[source] = loop
        advance(loop, settings.random_steps)  # the random steps, not timed
    sb3 = sb3_model(env_id, settings)
    if sb3 is not None:
        sb3.learn(settings.random_steps)
        runners["stable-baselines3"] = sb3
    wall, cpu = dict.fromkeys(runners, 0.0), dict.fromkeys(runners, 0.0)
    for k in range(chunks):
        for name, runner in runners.items():
            t, c = time.perf_counter(), time.process_time()
            if name == "stable-baselines3":
                runner.learn(chunk_steps, reset_num_timesteps=False)
            else:
                advance(runner, settings.random_steps + (k + 1) * chunk_steps)
            wall[name] += time.perf_counter() - t
            cpu[name] += time.process_time() - c
    steps = chunks * chunk_steps
    sac = settings.sac
    print(f"{steps} steps each, 1 SAC update per step, batch {sac.batch_size}, networks "
          f"{list(sac.hidden_dims)}, {settings.disc_updates} discriminator updates per "
          f"{settings.round_steps} steps. CPU time is this process's (torch threads as set): on a "
          "loaded machine it is the fairer clock.\n")
    print("| learner | env steps/s (wall) | env steps/s (CPU) | ratio to SAC, wall | ratio to SAC, CPU |")
    print("|---|---|---|---|---|")
    for name in runners:
        label = LEARNERS.get(name, f"{name} SAC, true reward")
        print(f"| {label} | {steps / wall[name]:.1f} | {steps / cpu[name]:.1f} | "
              f"{wall['env'] / wall[name]:.2f}x | {cpu['env'] / cpu[name]:.2f}x |")


LEARNERS = {"env": "SAC, true reward", "discriminator": "AIRL loop"}


def advance(loop: AdversarialLoop, until: int) -> None:
    loop.settings = replace(loop.settings, env_steps=until)
    loop.run()


def sb3_model(env_id: str, settings: Any) -> Any:
    """stable-baselines3's SAC with the same networks, batch and update ratio, when it is
    installed (it is not a dependency: ``pip install stable-baselines3``)."""
    try:
        from stable_baselines3 import SAC
    except ImportError:
        print("(stable-baselines3 not installed: its SAC not measured)")
        return None
    from learning.envs.registry import make_env

    return SAC(
        "MlpPolicy", make_env(env_id), learning_rate=settings.sac.lr, batch_size=settings.sac.batch_size,
        learning_starts=settings.random_steps, train_freq=1, gradient_steps=1, device="cpu", seed=0,
        policy_kwargs={"net_arch": list(settings.sac.hidden_dims)},
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", default="quality,ranking,rl,speed")
    parser.add_argument("--envs", default=",".join(ENVS))
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--eval-every", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    only, envs = args.only.split(","), args.envs.split(",")
    load = os.getloadavg()[0]
    print(f"# irl_quality: {DEMO_EPISODES} demonstrations, torch threads {args.threads}, load {load:.1f}")
    if "speed" in only:
        speed(envs[0])
    if {"quality", "ranking", "rl"} & set(only):
        rewards = quality(envs, args.episodes, args.eval_every)
        reward, _, score = rewards[envs[0]]
        if "ranking" in only:
            ranking(envs[0], reward)
        if "rl" in only:
            rl_on(envs[0], reward, score)


if __name__ == "__main__":
    main()
