"""A learned reward: the discriminator of adversarial IRL, kept (safetensors + JSON) and served.

AIRL (Fu, Luo & Levine, 2018) learns f(s, a, s') = g(s[, a]) + gamma·h(s') - h(s); g is the
reward, h a shaping term that soaks up the dynamics-dependent part, so g (state-only by
default) transfers. AIRL's discriminator is exp(f) / (exp(f) + pi(a|s)); with an off-policy
learner whose replay holds actions of many past policies, this one is sigmoid(f), and SAC's
own entropy bonus stands in for the -log pi(a|s) of AIRL's reward f - log pi: on Pendulum
from 2 demonstrations (64x64 networks, 10k env steps) sigmoid(f) gave 0.916 normalised and
f - log pi 0.656. GAIL (Ho & Ermon, 2016) learns D(s, a); its reward is the logit
log D - log(1 - D).

Both see standardised observations (the demonstrations' statistics), actions mapped to
[-1, 1] by the action box, and an absorbing flag: an episode that terminates goes on in an
absorbing state whose reward is learnt too (Kostrikov et al., 2019), so ending early is
neither free nor forced by the reward's sign. ``score`` answers ``POST /v1/rewards``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
import safetensors.torch
import torch
from torch import Tensor, nn

from learning.data.demonstrations import ActionSpec
from learning.tensor_files import load_safetensors, load_state

REWARD_FORMAT = "bcserve-reward"
REWARD_FORMAT_VERSION = 1
RewardKind = Literal["airl", "gail"]


@dataclass(frozen=True)
class RewardSpec:
    """Everything needed to rebuild a learned reward, stored as its JSON."""

    kind: RewardKind
    observation_dim: int
    action: ActionSpec
    state_only: bool = True
    """g depends on the state alone (AIRL's default); GAIL is never state-only."""
    hidden_dims: tuple[int, ...] = (256, 256)
    gamma: float = 0.99
    """AIRL's shaping discount (the RL learner's)."""
    env_id: str | None = None
    """The env it was learnt in."""
    reward_scale: float = 1.0
    """Served rewards are g / reward_scale (the RL learner trained on that scale)."""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def needs_actions(self) -> bool:
        return not self.state_only

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.update(
            format=REWARD_FORMAT, format_version=REWARD_FORMAT_VERSION,
            action=self.action.to_dict(), hidden_dims=list(self.hidden_dims),
        )
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RewardSpec:
        if d.get("format") != REWARD_FORMAT or d.get("format_version") != REWARD_FORMAT_VERSION:
            raise ValueError(f"reward config: not a {REWARD_FORMAT} v{REWARD_FORMAT_VERSION} file")
        try:
            spec = cls(
                kind=d["kind"], observation_dim=int(d["observation_dim"]),
                action=ActionSpec.from_dict(d["action"]), state_only=bool(d["state_only"]),
                hidden_dims=tuple(int(h) for h in d["hidden_dims"]), gamma=float(d["gamma"]),
                env_id=d.get("env_id"), reward_scale=float(d.get("reward_scale", 1.0)),
                extra=dict(d.get("extra") or {}),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"reward config: {e}") from None
        spec.check()
        return spec

    def check(self) -> None:
        """ValueError naming the first field that cannot describe a reward network."""
        if self.kind not in ("airl", "gail"):
            raise ValueError(f"reward config: kind must be airl | gail, got {self.kind!r}")
        if self.kind == "gail" and self.state_only:
            raise ValueError("reward config: a gail reward depends on actions (state_only false)")
        if self.action.type != "continuous" or self.action.low is None or self.action.high is None:
            raise ValueError("reward config: action must be continuous with low and high bounds")
        if self.observation_dim < 1 or not self.hidden_dims or min(self.hidden_dims) < 1:
            raise ValueError("reward config: observation_dim and hidden_dims must be positive")
        if not (0 < self.gamma <= 1) or not self.reward_scale > 0:
            raise ValueError("reward config: gamma must be in (0, 1] and reward_scale > 0")


def mlp(
    input_dim: int, hidden_dims: Sequence[int], output_dim: int = 1, generator: torch.Generator | None = None
) -> nn.Sequential:
    """A plain ReLU MLP (the discriminator needs double backward for its gradient penalty), its
    weights drawn as ``nn.Linear`` draws them but from ``generator`` when one is given."""
    layers: list[nn.Module] = []
    for width in [*hidden_dims, output_dim]:
        layer = nn.Linear(input_dim, width)
        if generator is not None:
            bound = input_dim**-0.5
            with torch.no_grad():
                layer.weight.uniform_(-bound, bound, generator=generator)
                layer.bias.uniform_(-bound, bound, generator=generator)
        layers += [layer, nn.ReLU()]
        input_dim = width
    return nn.Sequential(*layers[:-1])


class RewardNet(nn.Module):
    """g (and AIRL's h) over [standardised state, absorbing flag (, action in [-1, 1])]."""

    observation_mean: Tensor
    observation_std: Tensor
    action_mid: Tensor
    action_half: Tensor

    def __init__(self, spec: RewardSpec, generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.spec = spec
        dim, act_dim = spec.observation_dim, spec.action.dim
        self.register_buffer("observation_mean", torch.zeros(dim))
        self.register_buffer("observation_std", torch.ones(dim))
        low, high = np.asarray(spec.action.low, np.float32), np.asarray(spec.action.high, np.float32)
        self.register_buffer("action_mid", torch.from_numpy((high + low) / 2))
        self.register_buffer("action_half", torch.from_numpy(np.maximum((high - low) / 2, 1e-6)))
        self.g = mlp(dim + 1 + (0 if spec.state_only else act_dim), spec.hidden_dims, generator=generator)
        self.h = mlp(dim + 1, spec.hidden_dims, generator=generator) if spec.kind == "airl" else None

    def state(self, observations: Tensor, absorbing: Tensor) -> Tensor:
        """(N, obs_dim) raw states, (N,) absorbing flags -> (N, obs_dim + 1) features (an
        absorbing state is all zeros but its flag)."""
        x = (observations - self.observation_mean) / self.observation_std
        flag = absorbing.to(x.dtype).unsqueeze(-1)
        return torch.cat([x * (1 - flag), flag], dim=-1)

    def scaled_actions(self, actions: Tensor) -> Tensor:
        return (actions - self.action_mid) / self.action_half

    def g_inputs(self, state: Tensor, actions: Tensor | None) -> Tensor:
        if self.spec.state_only:
            return state
        assert actions is not None, "an action-dependent reward needs actions"
        return torch.cat([state, self.scaled_actions(actions)], dim=-1)

    def reward(self, state: Tensor, actions: Tensor | None = None) -> Tensor:
        """g for (N, obs_dim + 1) state features [and (N, act_dim) actions] -> (N,)."""
        return self.g(self.g_inputs(state, actions)).squeeze(-1)

    def logits(self, state: Tensor, actions: Tensor, next_state: Tensor) -> Tensor:
        """The discriminator's logit that a transition is the expert's, (N,): AIRL's
        f(s, a, s') = g + gamma·h(s') - h(s), GAIL's D(s, a). It is also the learner's reward."""
        if self.h is None:
            return self.reward(state, actions)
        return self.shaped(state, actions, next_state)

    def shaped(self, state: Tensor, actions: Tensor | None, next_state: Tensor) -> Tensor:
        """AIRL's f(s, a, s') (the reward the policy was trained on), (N,)."""
        assert self.h is not None
        h, h_next = self.h(torch.cat([state, next_state])).squeeze(-1).split(len(state))
        return self.reward(state, actions) + self.spec.gamma * h_next - h


class LearnedReward:
    """A stored learned reward: score rows, save to and load from safetensors + JSON."""

    def __init__(self, spec: RewardSpec, net: RewardNet | None = None) -> None:
        self.spec = spec
        self.net = (net or RewardNet(spec)).eval()

    def score(
        self,
        observations: Any,
        actions: Any | None = None,
        next_observations: Any | None = None,
    ) -> dict[str, np.ndarray]:
        """``{"rewards": (N,)}`` (g / reward_scale) for N rows, plus ``"shaped"`` (AIRL's f)
        when ``next_observations`` are given; ValueError naming a missing or bad field."""
        obs = _rows(observations, "observations", self.spec.observation_dim)
        n = len(obs)
        act = None
        if self.spec.needs_actions or actions is not None:
            if actions is None:
                raise ValueError(f"actions: this {self.spec.kind} reward depends on actions; one per row")
            act = _rows(actions, "actions", self.spec.action.dim, n)
        nxt = None if next_observations is None else _rows(
            next_observations, "next_observations", self.spec.observation_dim, n
        )
        with torch.no_grad():
            state = self.net.state(torch.from_numpy(obs), torch.zeros(n))
            act_t = None if act is None else torch.from_numpy(act)
            out = {"rewards": self.net.reward(state, act_t) / self.spec.reward_scale}
            if nxt is not None and self.net.h is not None:
                next_state = self.net.state(torch.from_numpy(nxt), torch.zeros(n))
                out["shaped"] = self.net.shaped(state, act_t, next_state) / self.spec.reward_scale
        return {k: v.numpy().astype(np.float32) for k, v in out.items()}

    def to_files(self) -> tuple[bytes, str]:
        """(safetensors bytes of the networks and their normalisation, JSON spec)."""
        tensors = {k: v.detach().contiguous() for k, v in self.net.state_dict().items()}
        data = safetensors.torch.save(tensors, metadata={"format": REWARD_FORMAT})
        return data, json.dumps(self.spec.to_dict(), sort_keys=True)

    @classmethod
    def from_files(cls, weights: bytes, config_json: str) -> LearnedReward:
        """Rebuild from ``to_files`` output; corrupted or mismatched files raise ValueError."""
        try:
            config = json.loads(config_json)
        except (TypeError, ValueError) as e:
            raise ValueError(f"reward config: not valid JSON ({e})") from None
        if not isinstance(config, dict):
            raise ValueError("reward config: not a JSON object")
        spec = RewardSpec.from_dict(config)
        net = RewardNet(spec)
        load_state(net, load_safetensors(weights, "reward weights"), "reward weights")
        return cls(spec, net)


def _rows(values: Any, name: str, width: int, count: int | None = None) -> np.ndarray:
    """(N, width) finite float32 (N = count when given); ValueError naming ``name`` otherwise."""
    try:
        arr = np.asarray(values, dtype=np.float32)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be numbers") from None
    if arr.ndim != 2 or arr.shape[1] != width:
        raise ValueError(f"{name}: expected shape (rows, {width}), got {arr.shape}")
    if count is not None and len(arr) != count:
        raise ValueError(f"{name}: got {len(arr)} rows for {count} observations")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains NaN or Inf")
    return np.ascontiguousarray(arr)
