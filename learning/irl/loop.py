"""The interaction loop of ``airl``, ``gail`` and ``rl``: SAC in one env, on a learnt reward.

Every env step adds a transition to the replay buffer and (after ``random_steps`` uniform
random ones) takes one SAC step whose rewards the current reward gives the
sampled batch. Every ``round_steps`` env steps a round ends: the discriminator (AIRL, GAIL)
takes ``disc_updates`` steps on demonstration vs replay batches, one row of figures joins
``history``, and a checkpoint may be written. A checkpoint (``to_bytes``) holds the networks,
every optimiser's moments, the replay buffer, both RNG streams and the loop's counters; a
resumed run starts a fresh episode at the next round, so it learns the same way but is not
bit-identical to an uninterrupted one (the env's own state is not saved).

Rewards: ``"discriminator"`` (its logit: AIRL's f(s, a, s'), GAIL's D(s, a)), ``"learned"``
(a stored reward's g, ``rl``) or ``"env"`` (the true reward: the reference the benchmark
compares throughput and returns with).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
import safetensors.torch
import torch
from torch import Tensor

from learning.data.demonstrations import Demonstrations, consecutive_pairs
from learning.envs.registry import action_spec, make_env
from learning.irl.reward import LearnedReward, RewardNet, RewardSpec
from learning.irl.sac import ReplayBuffer, Sac, SacSettings, transitions_of
from learning.tensor_files import load_safetensors, safetensors_metadata
from learning.train.optim import FusedAdamW

CHECKPOINT_FORMAT = "bcserve-irl-checkpoint"
EPISODE_SEED_OFFSET = 20_000
"""Training episodes reset with seeds from ``seed + EPISODE_SEED_OFFSET`` on, away from the
seeds evaluations use."""
RewardSource = Literal["discriminator", "learned", "env"]
SCORE_EVERY = 64
"""New rows are scored in batches of this many; until then they are not sampled."""


@dataclass(frozen=True)
class LoopSettings:
    """How the loop runs (the algorithms' options fill it)."""

    env_steps: int = 30_000
    random_steps: int = 1_000
    round_steps: int = 1_000
    disc_updates: int = 100
    demo_batch: int = 256
    gradient_penalty: float = 10.0
    disc_lr: float = 3e-4
    reward_normalization: bool = True
    sac: SacSettings = field(default_factory=SacSettings)
    seed: int = 0


@dataclass
class LoopState:
    """The loop's plain counters, stored as JSON in a checkpoint."""

    env_steps: int = 0
    episodes: int = 0
    rounds: int = 0
    reward_std: float = 1.0
    history: list[dict[str, Any]] = field(default_factory=list)
    episode_returns: list[float] = field(default_factory=list)
    """True returns of the episodes finished in the current round (where the env has a reward)."""
    episode_learned: list[float] = field(default_factory=list)
    """The learnt reward's sums over the same episodes."""


class Demonstrated:
    """The demonstrations as discriminator rows with absorbing flags (terminals -> absorbing)."""

    def __init__(self, demos: Demonstrations, to_unit: Callable[[np.ndarray], np.ndarray]) -> None:
        rows, successors = consecutive_pairs(demos)
        next_obs = np.asarray(successors, np.float32)
        observations = demos.observations[rows].astype(np.float32)
        terminals = np.zeros(len(rows), np.bool_) if demos.terminals is None else demos.terminals[rows]
        flat = transitions_of(observations, next_obs, terminals)
        assert demos.actions is not None
        actions = to_unit(np.asarray(demos.actions, np.float32)[rows])
        act = np.concatenate([actions, np.zeros((int(terminals.sum()), actions.shape[1]), np.float32)])
        self.tensors = {
            "observations": torch.from_numpy(flat["observations"]),
            "actions": torch.from_numpy(act),
            "next_observations": torch.from_numpy(flat["next_observations"]),
            "absorbing": torch.from_numpy(flat["absorbing"]),
            "next_absorbing": torch.from_numpy(flat["next_absorbing"]),
        }
        self.size = len(act)

    def sample(self, rng: np.random.Generator, batch: int) -> dict[str, Tensor]:
        rows = torch.from_numpy(rng.integers(self.size, size=batch))
        return {k: v[rows] for k, v in self.tensors.items()}


class AdversarialLoop:
    """SAC in ``env_id`` on a reward from ``source``; see the module docstring."""

    def __init__(
        self,
        env_id: str,
        settings: LoopSettings,
        *,
        source: RewardSource,
        demos: Demonstrations | None = None,
        reward_spec: RewardSpec | None = None,
        reward: LearnedReward | None = None,
    ) -> None:
        self.env_id, self.settings, self.source = env_id, settings, source
        self.action = action_spec(env_id)
        if self.action.type != "continuous":
            raise ValueError(f"env_id: inverse RL and rl need continuous actions, not {self.action.type}")
        self.env = make_env(env_id)
        obs_dim = int(np.prod(self.env.observation_space.shape or (0,)))
        self.generator = torch.Generator().manual_seed(settings.seed)
        self.rng = np.random.default_rng([settings.seed, 1])
        self.sac = Sac(obs_dim, self.action, settings.sac, generator=self.generator)
        # room for an absorbing row after every step: the buffer never wraps
        self.buffer = ReplayBuffer(2 * settings.env_steps + 1, obs_dim, self.action.dim)
        self.scored = 0
        """Buffer rows [0, scored) hold the current reward (``refresh_rewards``)."""
        self.state = LoopState()
        self.demos: Demonstrated | None = None
        self.net: RewardNet | None = None
        self.disc_opt: FusedAdamW | None = None
        if source == "discriminator":
            assert demos is not None and reward_spec is not None
            self.demos = Demonstrated(demos, self.sac.from_env)
            self.net = RewardNet(reward_spec, generator=self.generator)
            self.disc_opt = FusedAdamW(list(self.net.parameters()), lr=settings.disc_lr, weight_decay=0.0)
            self._set_statistics(demos.observations)
            self._demo_observations = demos.observations
        elif source == "learned":
            assert reward is not None
            self.net = reward.net
            self.sac.observation_mean.copy_(reward.net.observation_mean)
            self.sac.observation_std.copy_(reward.net.observation_std)
        self.scale = reward.spec.reward_scale if reward is not None else 1.0

    def _set_statistics(self, observations: np.ndarray) -> None:
        """Standardise every network's inputs by ``observations``' statistics, the spread
        floored at a tenth of the largest. First the demonstrations'; once the random steps
        are done, the demonstrations' and the random exploration's together: a scripted
        expert's states can be so narrow that the learner's would sit hundreds of spreads
        away, and the discriminator's reward would be all extremes."""
        obs = np.asarray(observations, np.float64)
        mean, std = obs.mean(0), obs.std(0)
        std = np.maximum(std, 0.1 * max(float(std.max()), 1e-3))
        for target in (self.sac.observation_mean, self.sac.observation_std):
            target.copy_(torch.as_tensor(mean if target is self.sac.observation_mean else std))
        assert self.net is not None
        self.net.observation_mean.copy_(self.sac.observation_mean)
        self.net.observation_std.copy_(self.sac.observation_std)

    # --- rewards -----------------------------------------------------------------------

    def refresh_rewards(self, *, all_rows: bool = False) -> None:
        """Score the buffer's rows the current reward has not scored yet, or all of them (after
        the discriminator or the input statistics changed). The reward only changes at a
        round's end, so scoring each row once per round is the same as scoring every sampled
        batch, at a small part of the cost; normalisation divides by the spread of all rows."""
        if self.source == "env":
            return
        start, stop = (0 if all_rows else self.scored), self.buffer.size
        rewards = self.buffer.arrays["rewards"]
        for low in range(start, stop, 4096):
            rewards[low : min(low + 4096, stop)] = self._score_rows(low, min(low + 4096, stop))
        self.scored = stop
        if all_rows and self.source == "discriminator" and self.settings.reward_normalization and stop > 1:
            self.state.reward_std = max(float(rewards[:stop].std()), 1e-6)

    def _score_rows(self, start: int, stop: int) -> np.ndarray:
        """The current reward of buffer rows [start, stop), before normalisation."""
        assert self.net is not None
        rows = {k: torch.from_numpy(v[start:stop]) for k, v in self.buffer.arrays.items()}
        with torch.no_grad():
            state = self.net.state(rows["observations"], rows["absorbing"])
            actions = self.sac.to_env_tensor(rows["actions"])
            if self.source == "learned":
                return (self.net.reward(state, actions) / self.scale).numpy()
            next_state = self.net.state(rows["next_observations"], rows["next_absorbing"])
            return self.net.logits(state, actions, next_state).numpy()

    def rewards(self, batch: dict[str, Tensor]) -> Tensor:
        """The reward SAC learns from for a replay batch, (N,)."""
        if self.source == "env":
            return batch["env_rewards"]
        if self.source == "discriminator" and self.settings.reward_normalization:
            return batch["rewards"] / self.state.reward_std
        return batch["rewards"]

    def learned_sum(self, observations: np.ndarray, actions: np.ndarray) -> float:
        """The learnt reward g summed over one episode's rows (actions in [-1, 1])."""
        if self.net is None:
            return float("nan")
        with torch.no_grad():
            obs = torch.from_numpy(np.asarray(observations, np.float32))
            state = self.net.state(obs, torch.zeros(len(obs), dtype=torch.bool))
            act = self.sac.to_env_tensor(torch.from_numpy(np.asarray(actions, np.float32)))
            return float(self.net.reward(state, act).sum()) / self.scale

    # --- discriminator -----------------------------------------------------------------

    def train_discriminator(self) -> dict[str, float]:
        """``disc_updates`` steps of logistic loss (demonstrations 1, learner 0) plus the
        gradient penalty on interpolated rows; figures of the last step."""
        assert self.net is not None and self.demos is not None and self.disc_opt is not None
        n = self.settings.demo_batch
        labels = torch.cat([torch.ones(n), torch.zeros(n)])
        loss = logits = torch.zeros(0)
        for _ in range(self.settings.disc_updates):
            expert = self.demos.sample(self.rng, n)
            learner = self.buffer.sample(self.rng, n)
            both = {k: torch.cat([expert[k], learner[k]]) for k in expert}  # one pass for both
            state = self.net.state(both["observations"], both["absorbing"])
            next_state = self.net.state(both["next_observations"], both["next_absorbing"])
            actions = self.sac.to_env_tensor(both["actions"])
            logits = self.net.logits(state, actions, next_state)
            loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, labels)
            if self.settings.gradient_penalty > 0:
                inputs = (state, actions, next_state)
                penalty = self._penalty(tuple(t[:n] for t in inputs), tuple(t[n:] for t in inputs))
                loss = loss + self.settings.gradient_penalty * penalty
            loss.backward()
            self.disc_opt.step()
        accuracy = float(((logits.detach() > 0) == labels.bool()).float().mean())
        return {"disc_loss": float(loss.detach()), "disc_accuracy": accuracy}

    def _penalty(self, expert: tuple[Tensor, ...], learner: tuple[Tensor, ...]) -> Tensor:
        """(||grad of the logit at a random interpolation of the two batches|| - 1)^2, the
        gradient taken w.r.t. the state features but their absorbing flag, and the actions.
        InvertedDoublePendulum-v5 from 2 demonstrations (64x64, 40k env steps): 1.000
        normalised this way, 0.603 with the flag penalised too (the same 4 of 10 starts
        ended within 16 steps in every variant tried), 0.011 without absorbing states."""
        assert self.net is not None
        mix = torch.rand(len(expert[0]), 1, generator=self.generator)
        state, actions, next_state = (
            (mix * e + (1 - mix) * other).requires_grad_(True)
            for e, other in zip(expert, learner, strict=True)
        )
        mixed = [state, actions, next_state]
        logit = self.net.logits(state, actions, next_state)
        grads = torch.autograd.grad(logit.sum(), mixed, create_graph=True, allow_unused=True)
        # the absorbing flag (the states' last column) is left out: a 1-Lipschitz logit could
        # not put the absorbing state (zeros, the mean state) much below the expert's states
        # otherwise, and ending an episode early would beat staying in a poor state.
        kept = [g if g is None or k == 1 else g[:, :-1] for k, g in enumerate(grads)]
        norm = torch.cat([g for g in kept if g is not None], dim=-1).norm(dim=-1)
        return (norm - 1).square().mean()

    # --- the loop ----------------------------------------------------------------------

    def run(self, on_round: Callable[[AdversarialLoop], None] | None = None) -> None:
        """Interact until ``env_steps``, calling ``on_round`` after every round's figures."""
        s, st = self.settings, self.state
        obs, _ = self.env.reset(seed=s.seed + EPISODE_SEED_OFFSET + st.episodes)
        episode_obs: list[np.ndarray] = []
        episode_act: list[np.ndarray] = []
        true_return = 0.0
        figures: dict[str, float] = {}
        while st.env_steps < s.env_steps:
            if st.env_steps < s.random_steps:
                unit = self.rng.uniform(-1, 1, size=self.action.dim).astype(np.float32)
            else:
                unit = self.sac.act(obs[None], self.generator, explore=True)[0]
            next_obs, env_reward, terminated, truncated, _ = self.env.step(self.sac.to_env(unit))
            absorbing = terminated and self.source != "env"
            self.buffer.add(
                observations=obs, actions=unit, next_observations=next_obs, env_rewards=env_reward,
                done=terminated and not absorbing, absorbing=False, next_absorbing=absorbing,
            )
            if absorbing:  # the episode goes on in the absorbing state
                self.buffer.add(
                    observations=0.0, actions=0.0, next_observations=0.0, env_rewards=0.0,
                    done=False, absorbing=True, next_absorbing=True,
                )
            episode_obs.append(obs)
            episode_act.append(unit)
            true_return += float(env_reward)
            st.env_steps += 1
            obs = next_obs
            if terminated or truncated:
                st.episode_returns.append(true_return)
                st.episode_learned.append(self.learned_sum(np.stack(episode_obs), np.stack(episode_act)))
                st.episodes += 1
                episode_obs, episode_act, true_return = [], [], 0.0
                obs, _ = self.env.reset(seed=s.seed + EPISODE_SEED_OFFSET + st.episodes)
            if st.env_steps == s.random_steps and self.source == "discriminator":
                explored = self.buffer.arrays["observations"][: self.buffer.size]
                self._set_statistics(np.concatenate([self._demo_observations, explored]))
                self.refresh_rewards(all_rows=True)
            if st.env_steps >= s.random_steps:
                if self.scored == 0 or self.buffer.size - self.scored >= SCORE_EVERY:
                    self.refresh_rewards()
                scored = None if self.source == "env" else self.scored
                batch = self.buffer.sample(self.rng, s.sac.batch_size, rows_below=scored)
                figures = self.sac.update(
                    batch["observations"], batch["absorbing"], batch["actions"], self.rewards(batch),
                    batch["next_observations"], batch["next_absorbing"], batch["done"], self.generator,
                )
            if st.env_steps % s.round_steps == 0 or st.env_steps == s.env_steps:
                learning = self.source == "discriminator" and st.env_steps >= s.random_steps
                disc = self.train_discriminator() if learning else {}
                if learning:
                    self.refresh_rewards(all_rows=True)
                self._end_round({**figures, **disc})
                if on_round is not None:
                    on_round(self)

    def _end_round(self, figures: dict[str, float]) -> None:
        st = self.state
        st.rounds += 1
        row = {
            "env_steps": st.env_steps,
            "episodes": st.episodes,
            "disc_loss": figures.get("disc_loss"),
            "disc_accuracy": figures.get("disc_accuracy"),
            "actor_loss": figures.get("actor_loss"),
            "critic_loss": figures.get("critic_loss"),
            "alpha": figures.get("alpha"),
            "true_return": _mean(st.episode_returns),
            "learned_return": _mean(st.episode_learned) if self.net is not None else None,
        }
        st.history.append(row)
        st.episode_returns, st.episode_learned = [], []

    # --- results and checkpoints -------------------------------------------------------

    def learned_reward(self, spec: RewardSpec) -> LearnedReward:
        """The discriminator's reward, served at the scale SAC learnt on."""
        assert self.net is not None
        scale = self.state.reward_std if self.settings.reward_normalization else 1.0
        spec = RewardSpec(**{**asdict(spec), "action": spec.action, "reward_scale": scale})
        net = RewardNet(spec)
        net.load_state_dict(self.net.state_dict())
        return LearnedReward(spec, net)

    def to_bytes(self, fingerprint: str) -> bytes:
        tensors = {**self.sac.state_tensors(), **self.buffer.state_tensors()}
        tensors["rng.torch"] = self.generator.get_state()
        if self.source == "discriminator":
            assert self.net is not None and self.disc_opt is not None
            tensors.update({f"disc.{k}": v.detach().clone() for k, v in self.net.state_dict().items()})
            tensors["opt.disc.step"] = self.disc_opt.step_count.clone()
            for i, (m, v) in enumerate(zip(self.disc_opt.exp_avg, self.disc_opt.exp_avg_sq, strict=True)):
                tensors[f"opt.disc.exp_avg.{i}"], tensors[f"opt.disc.exp_avg_sq.{i}"] = m.clone(), v.clone()
        meta = {
            "format": CHECKPOINT_FORMAT,
            "fingerprint": fingerprint,
            "state": json.dumps(asdict(self.state)),
            "buffer": json.dumps([self.buffer.size, self.buffer.position]),
            "rng": json.dumps(self.rng.bit_generator.state),
        }
        return safetensors.torch.save({k: v.contiguous() for k, v in tensors.items()}, metadata=meta)

    def restore(self, data: bytes, fingerprint: str) -> None:
        """Continue from ``to_bytes`` output of the same run; ValueError if it is another's."""
        meta = safetensors_metadata(data, "irl checkpoint")
        if meta.get("format") != CHECKPOINT_FORMAT or meta.get("fingerprint") != fingerprint:
            raise ValueError("irl checkpoint: belongs to another configuration or dataset")
        tensors = load_safetensors(data, "irl checkpoint")
        self.sac.load_state_tensors(tensors)
        size, position = json.loads(meta["buffer"])
        self.buffer.load_state_tensors(tensors, size, position)
        self.generator.set_state(tensors["rng.torch"])
        self.rng.bit_generator.state = json.loads(meta["rng"])
        self.state = LoopState(**json.loads(meta["state"]))
        self.scored = 0  # scored again by the restored reward
        if self.source == "discriminator":
            assert self.net is not None and self.disc_opt is not None
            self.net.load_state_dict({k[5:]: v for k, v in tensors.items() if k.startswith("disc.")})
            with torch.no_grad():
                self.disc_opt.step_count.copy_(tensors["opt.disc.step"])
                for i, (m, v) in enumerate(zip(self.disc_opt.exp_avg, self.disc_opt.exp_avg_sq, strict=True)):
                    m.copy_(tensors[f"opt.disc.exp_avg.{i}"])
                    v.copy_(tensors[f"opt.disc.exp_avg_sq.{i}"])


def fingerprint(*parts: Any, demos: Demonstrations | None = None) -> str:
    """SHA-256 of the settings (JSON) and the demonstrations' arrays."""
    h = hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode())
    if demos is not None:
        for a in (demos.observations, demos.actions, demos.episode_ids, demos.next_observations):
            if a is not None:
                h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _mean(values: list[float]) -> float | None:
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else None
