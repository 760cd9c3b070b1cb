"""Soft actor-critic (Haarnoja et al., 2018), the off-policy learner of inverse RL and ``rl``.

A tanh-Gaussian actor, twin Q critics with Polyak-averaged targets and a learnt entropy
temperature. The actor is an ``EnsembleMLP`` of one member whose output holds the Gaussian's
mean and log-std; its mean half is exactly an ``mlp`` family policy with ``bound_actions``
(tanh into the box), so ``to_policy`` hands the trained actor over as an ordinary version.
The twin critics are one two-member ``EnsembleMLP`` (one batched matmul per layer).

Critics see [standardised state, absorbing flag, action in [-1, 1]]: an episode that
terminates goes on in an absorbing state (all zeros but the flag; its action is 0) whose
value is learnt from its reward, as DAC does (Kostrikov et al., 2019), so the learner is
not biased towards ending or prolonging episodes by the sign of a learnt reward. With the
env's own reward (``absorbing=False``) terminal transitions simply do not bootstrap.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from learning.data.demonstrations import ActionSpec
from learning.models.mlp import EnsembleMLP, MLPPolicy
from learning.serving.policy import Policy
from learning.spec import PolicySpec
from learning.train.optim import FusedAdamW

LOG_STD_RANGE = (-5.0, 2.0)
_LOG2 = math.log(2.0)


@dataclass(frozen=True)
class SacSettings:
    """The learner's hyper-parameters (the algorithms' options fill them)."""

    hidden_dims: tuple[int, ...] = (256, 256)
    lr: float = 3e-4
    batch_size: int = 256
    gamma: float = 0.99
    tau: float = 0.005
    initial_alpha: float = 1.0


def squashed_log_prob(u: Tensor, mean: Tensor, log_std: Tensor) -> Tensor:
    """log pi(tanh(u)) of a tanh-Gaussian, summed over action dims: (..., A) -> (...)."""
    z = (u - mean) / log_std.exp()
    gaussian = -0.5 * z.square() - log_std - 0.5 * math.log(2 * math.pi)
    jacobian = 2 * (_LOG2 - u - nn.functional.softplus(-2 * u))  # log(1 - tanh(u)^2), stably
    return (gaussian - jacobian).sum(-1)


class Sac(nn.Module):
    """Actor, twin critics, their targets and the temperature, with one optimiser each."""

    observation_mean: Tensor
    observation_std: Tensor

    def __init__(
        self,
        observation_dim: int,
        action: ActionSpec,
        settings: SacSettings,
        *,
        observation_mean: np.ndarray | None = None,
        observation_std: np.ndarray | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.settings, self.action, self.observation_dim = settings, action, observation_dim
        self.act_dim = action.dim
        low, high = torch.tensor(action.low), torch.tensor(action.high)
        self._mid, self._half = (high + low) / 2, (high - low) / 2
        mean = np.zeros(observation_dim) if observation_mean is None else observation_mean
        std = np.ones(observation_dim) if observation_std is None else observation_std
        self.register_buffer("observation_mean", torch.as_tensor(mean, dtype=torch.float32).clone())
        self.register_buffer("observation_std", torch.as_tensor(std, dtype=torch.float32).clamp_min(1e-6))
        hidden = settings.hidden_dims
        self.actor = EnsembleMLP(
            ensemble_size=1, input_dim=observation_dim, output_dim=2 * self.act_dim,
            hidden_dims=hidden, generator=generator,
        )
        self.critic = EnsembleMLP(
            ensemble_size=2, input_dim=observation_dim + 1 + self.act_dim, output_dim=1,
            hidden_dims=hidden, generator=generator,
        )
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(settings.initial_alpha)))
        self.target_entropy = -float(self.act_dim)
        self.actor_opt = FusedAdamW(list(self.actor.parameters()), lr=settings.lr, weight_decay=0.0)
        self.critic_opt = FusedAdamW(list(self.critic.parameters()), lr=settings.lr, weight_decay=0.0)
        self.alpha_opt = FusedAdamW([self.log_alpha], lr=settings.lr, weight_decay=0.0)

    # --- acting ------------------------------------------------------------------------

    def normalized(self, observations: Tensor) -> Tensor:
        return (observations - self.observation_mean) / self.observation_std

    def state_features(self, observations: Tensor, absorbing: Tensor) -> Tensor:
        """(N, obs_dim), (N,) -> (N, obs_dim + 1): standardised state and absorbing flag."""
        flag = absorbing.to(torch.float32).unsqueeze(-1)
        return torch.cat([self.normalized(observations) * (1 - flag), flag], dim=-1)

    def gaussian(self, observations: Tensor) -> tuple[Tensor, Tensor]:
        """(N, obs_dim) raw observations -> (mean, log_std) of the pre-tanh Gaussian, (N, A) each."""
        out = self.actor(self.normalized(observations))[0]  # (N, 2A)
        mean, log_std = out[:, : self.act_dim], out[:, self.act_dim :]
        return mean, log_std.clamp(*LOG_STD_RANGE)

    def sample(self, observations: Tensor, generator: torch.Generator | None) -> tuple[Tensor, Tensor]:
        """Reparameterised actions in [-1, 1] and their log-probabilities, (N, A) and (N,)."""
        mean, log_std = self.gaussian(observations)
        noise = torch.randn(mean.shape, generator=generator)
        u = mean + log_std.exp() * noise
        return torch.tanh(u), squashed_log_prob(u, mean, log_std)

    @torch.no_grad()
    def act(self, observations: np.ndarray, generator: torch.Generator | None, *, explore: bool) -> Any:
        """(N, obs_dim) -> (N, A) actions in [-1, 1]: sampled, or the mean's tanh."""
        obs = torch.as_tensor(observations, dtype=torch.float32)
        if explore:
            return self.sample(obs, generator)[0].numpy()
        return torch.tanh(self.gaussian(obs)[0]).numpy()

    def to_env(self, actions: np.ndarray) -> np.ndarray:
        """Actions in [-1, 1] -> the env's box."""
        low, high = np.asarray(self.action.low, np.float32), np.asarray(self.action.high, np.float32)
        return (high + low) / 2 + (high - low) / 2 * actions

    def to_env_tensor(self, actions: Tensor) -> Tensor:
        """(N, A) actions in [-1, 1] -> the env's box, as a tensor."""
        return self._mid + self._half * actions

    def from_env(self, actions: np.ndarray) -> np.ndarray:
        low, high = np.asarray(self.action.low, np.float32), np.asarray(self.action.high, np.float32)
        return np.clip((np.asarray(actions, np.float32) - (high + low) / 2) / ((high - low) / 2), -1, 1)

    # --- learning ----------------------------------------------------------------------

    @property
    def alpha(self) -> Tensor:
        return self.log_alpha.exp()

    def q(self, state: Tensor, actions: Tensor, critic: EnsembleMLP | None = None) -> Tensor:
        """Both critics' values, (2, N)."""
        return (critic or self.critic)(torch.cat([state, actions], dim=-1)).squeeze(-1)

    def update(
        self,
        observations: Tensor,
        absorbing: Tensor,
        actions: Tensor,
        rewards: Tensor,
        next_observations: Tensor,
        next_absorbing: Tensor,
        done: Tensor,
        generator: torch.Generator | None,
    ) -> dict[str, float]:
        """One gradient step of the critics, the actor and the temperature on a batch."""
        alpha = self.alpha.detach()
        state = self.state_features(observations, absorbing)
        with torch.no_grad():
            next_actions, next_log_pi = self.sample(next_observations, generator)
            live = 1 - next_absorbing.to(torch.float32)  # an absorbing state acts 0, has no entropy
            next_state = self.state_features(next_observations, next_absorbing)
            target_q = self.q(next_state, next_actions * live.unsqueeze(-1), self.critic_target).min(0).values
            soft = target_q - alpha * next_log_pi * live
            target = rewards + self.settings.gamma * (1 - done.to(torch.float32)) * soft  # (N,)
        critic_loss = (self.q(state, actions) - target).square().mean(1).sum()
        critic_loss.backward()
        self.critic_opt.step()

        acting = absorbing.logical_not()  # absorbing states have no decision to learn
        pi_actions, log_pi = self.sample(observations[acting], generator)
        q_pi = self.q(state[acting], pi_actions).min(0).values
        actor_loss = (alpha * log_pi - q_pi).mean()
        grads = torch.autograd.grad(actor_loss, list(self.actor.parameters()))
        for p, g in zip(self.actor.parameters(), grads, strict=True):
            p.grad = g
        self.actor_opt.step()
        alpha_loss = -(self.log_alpha * (log_pi.detach() + self.target_entropy)).mean()
        alpha_loss.backward()
        self.alpha_opt.step()
        with torch.no_grad():
            for target_p, p in zip(self.critic_target.parameters(), self.critic.parameters(), strict=True):
                target_p.lerp_(p, self.settings.tau)
        return {
            "critic_loss": float(critic_loss.detach()) / 2,
            "actor_loss": float(actor_loss.detach()),
            "alpha": float(alpha),
            "entropy": -float(log_pi.detach().mean()),
        }

    # --- state -------------------------------------------------------------------------

    def optimizers(self) -> dict[str, FusedAdamW]:
        return {"actor": self.actor_opt, "critic": self.critic_opt, "alpha": self.alpha_opt}

    def state_tensors(self) -> dict[str, Tensor]:
        """Weights, targets, temperature and every optimiser's moments, for a checkpoint."""
        tensors = {f"sac.{k}": v.detach().clone() for k, v in self.state_dict().items()}
        for name, opt in self.optimizers().items():
            tensors[f"opt.{name}.step"] = opt.step_count.clone()
            for i, (m, v) in enumerate(zip(opt.exp_avg, opt.exp_avg_sq, strict=True)):
                tensors[f"opt.{name}.exp_avg.{i}"] = m.clone()
                tensors[f"opt.{name}.exp_avg_sq.{i}"] = v.clone()
        return tensors

    def load_state_tensors(self, tensors: dict[str, Tensor]) -> None:
        self.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("sac.")})
        with torch.no_grad():
            for name, opt in self.optimizers().items():
                opt.step_count.copy_(tensors[f"opt.{name}.step"])
                for i, (m, v) in enumerate(zip(opt.exp_avg, opt.exp_avg_sq, strict=True)):
                    m.copy_(tensors[f"opt.{name}.exp_avg.{i}"])
                    v.copy_(tensors[f"opt.{name}.exp_avg_sq.{i}"])

    def to_policy(self, extra: dict | None = None) -> Policy:
        """The deterministic actor (tanh of the mean, into the box) as an ``mlp`` policy."""
        spec = PolicySpec(
            observation_dim=self.observation_dim,
            action=self.action,
            hidden_dims=tuple(self.settings.hidden_dims),
            bound_actions=True,
            extra=dict(extra or {}),
        )
        model = MLPPolicy(spec)
        with torch.no_grad():
            model.normalizer.input_mean.copy_(self.observation_mean)
            model.normalizer.input_std.copy_(self.observation_std)
            last = len(model.mlp.weights) - 1
            for k, (w, b) in enumerate(zip(self.actor.weights, self.actor.biases, strict=True)):
                # the output layer is stored (E, out, in): its first A rows are the mean
                model.mlp.weights[k].copy_(w[:, : self.act_dim, :] if k == last else w)
                model.mlp.biases[k].copy_(b[..., : self.act_dim] if k == last else b)
        return Policy(spec, model)

    def warm_start(self, policy: Policy) -> None:
        """Start the actor's mean from an ``mlp`` policy with ``bound_actions`` and the same
        sizes (BC on the demonstrations); the log-std rows keep their initialisation."""
        model = policy.model
        assert isinstance(model, MLPPolicy) and policy.spec.bound_actions
        last = len(self.actor.weights) - 1
        with torch.no_grad():
            for k, (w, b) in enumerate(zip(model.mlp.weights, model.mlp.biases, strict=True)):
                if k == last:
                    self.actor.weights[k][:, : self.act_dim, :].copy_(w)
                    self.actor.biases[k][..., : self.act_dim].copy_(b)
                else:
                    self.actor.weights[k].copy_(w)
                    self.actor.biases[k].copy_(b)
            self.observation_mean.copy_(model.normalizer.input_mean)
            self.observation_std.copy_(model.normalizer.input_std)


class ReplayBuffer:
    """Transitions in preallocated numpy arrays (actions in [-1, 1]; ``rewards``: the learnt
    reward's, kept up to date by the loop), sampled uniformly."""

    def __init__(self, capacity: int, observation_dim: int, act_dim: int) -> None:
        self.capacity, self.size, self.position = capacity, 0, 0
        self.arrays = {
            "observations": np.zeros((capacity, observation_dim), np.float32),
            "actions": np.zeros((capacity, act_dim), np.float32),
            "next_observations": np.zeros((capacity, observation_dim), np.float32),
            "env_rewards": np.zeros(capacity, np.float32),
            "rewards": np.zeros(capacity, np.float32),
            "done": np.zeros(capacity, np.bool_),
            "absorbing": np.zeros(capacity, np.bool_),
            "next_absorbing": np.zeros(capacity, np.bool_),
        }

    def add(self, **row: Any) -> None:
        for name, value in row.items():
            self.arrays[name][self.position] = value
        self.position = (self.position + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(
        self, rng: np.random.Generator, batch: int, rows_below: int | None = None
    ) -> dict[str, Tensor]:
        """``batch`` rows drawn uniformly from the first ``rows_below`` (default: all)."""
        rows = rng.integers(self.size if rows_below is None else rows_below, size=batch)
        return {name: torch.from_numpy(a[rows]) for name, a in self.arrays.items()}

    def state_tensors(self) -> dict[str, Tensor]:
        return {f"buffer.{k}": torch.from_numpy(a[: self.size].copy()) for k, a in self.arrays.items()}

    def load_state_tensors(self, tensors: dict[str, Tensor], size: int, position: int) -> None:
        for name, a in self.arrays.items():
            a[:size] = tensors[f"buffer.{name}"].numpy()
        self.size, self.position = size, position


def transitions_of(
    observations: np.ndarray, next_observations: np.ndarray, terminals: np.ndarray
) -> dict[str, np.ndarray]:
    """Demonstration rows as learner-style rows with absorbing flags: a terminal transition
    leads to the absorbing state, and one absorbing self-loop is added per terminal."""
    terminal = np.asarray(terminals, np.bool_)
    n, k = len(observations), int(terminal.sum())
    dim = observations.shape[1]
    return {
        "observations": np.concatenate([observations, np.zeros((k, dim), np.float32)]),
        "next_observations": np.concatenate([next_observations, np.zeros((k, dim), np.float32)]),
        "absorbing": np.concatenate([np.zeros(n, np.bool_), np.ones(k, np.bool_)]),
        "next_absorbing": np.concatenate([terminal, np.ones(k, np.bool_)]),
    }
