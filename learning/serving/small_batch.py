"""The forward pass of an ``mlp`` policy for a few observations, in numpy.

One observation through a [256, 256] network is ~70k multiply-adds: torch's per-op
dispatch (about 25 ops from normalisation to the ensemble reduction, plus module calls and
``inference_mode``) costs several times the arithmetic, numpy's about a microsecond an op.
This runs the operations of ``MLPPolicy.serve`` in the same order on numpy views of the
model's parameters and buffers (in-place updates show through), so it answers as the torch
path does up to float32 rounding (``tests/learning/test_policy.py`` compares them).
Batches too large for one BLAS thread go through torch, which honours ``configure_torch``.
"""

from __future__ import annotations

import numpy as np

from learning.models.base import Prediction
from learning.models.mlp import MLPPolicy

MAX_LAYER_WORK = 2**18
"""rows x in x out of the largest layer: up to here a matmul is a few microseconds."""


class SmallBatchMLP:
    """Numpy views of an ``MLPPolicy`` and its ``serve`` for (B, obs_dim) observations."""

    def __init__(self, model: MLPPolicy) -> None:
        norm, mlp = model.normalizer, model.mlp
        kept = norm.observation_index.numpy()
        self.kept = None if len(kept) == norm.observation_features == model.spec.observation_dim else kept
        self.goal_conditioned = norm.goal_conditioned
        self.input_mean, self.input_std = norm.input_mean.numpy(), norm.input_std.numpy()
        last = mlp.num_layers - 1
        self.weights = [  # (E, in, out): the output layer is stored (E, out, in)
            w.detach().numpy().transpose(0, 2, 1) if k == last else w.detach().numpy()
            for k, w in enumerate(mlp.weights)
        ]
        self.biases = [b.detach().numpy() for b in mlp.biases]  # (E, 1, out)
        self.activation = mlp.activation
        self.discrete, self.bounded = model.discrete, norm.bounded
        if not self.discrete:
            self.action_mean, self.action_std = norm.action_mean.numpy(), norm.action_std.numpy()
        if self.bounded:
            low, high = norm.action_low.numpy(), norm.action_high.numpy()
            self.mid, self.half = (high + low) / 2, (high - low) / 2
        self.layer_work = max(w.shape[1] * w.shape[2] for w in self.weights)

    @classmethod
    def of(cls, model: object) -> SmallBatchMLP | None:
        """The numpy path of an ``mlp`` model (exactly that class: a subclass may serve otherwise)."""
        return cls(model) if type(model) is MLPPolicy and model.cameras is None else None

    def fits(self, rows: int) -> bool:
        return rows * self.layer_work <= MAX_LAYER_WORK

    def predict(self, observations: np.ndarray, goals: np.ndarray | None) -> Prediction:
        """Checked float32 (B, obs_dim) observations [and (B, goal_dim) goals] -> the prediction."""
        x = observations if self.kept is None else observations[:, self.kept]  # (B, kept)
        if self.goal_conditioned:
            x = np.concatenate([x, goals], axis=-1)  # (B, kept + goal_dim)
        h = (x - self.input_mean) / self.input_std  # (B, in), shared by the members
        last = len(self.weights) - 1
        for k in range(last):
            h = np.matmul(h, self.weights[k])  # (E, B, hidden_k)
            h += self.biases[k]
            self._activate(h)
        z = np.matmul(h, self.weights[last])  # (E, B, out)
        z += self.biases[last]
        return self._reduce(z) if self.discrete else self._reduce_continuous(self._to_env(z))

    def _activate(self, h: np.ndarray) -> None:
        if self.activation == "relu":
            np.maximum(h, 0, out=h)
        elif self.activation == "tanh":
            np.tanh(h, out=h)
        else:  # elu, alpha 1
            np.copyto(h, np.expm1(h), where=h <= 0)

    def _to_env(self, z: np.ndarray) -> np.ndarray:
        if self.bounded:
            return self.mid + self.half * np.tanh(z)
        return z * self.action_std + self.action_mean

    @staticmethod
    def _reduce_continuous(out: np.ndarray) -> Prediction:
        if len(out) == 1:  # one member: its action, spread 0 (what the mean and std give)
            return Prediction(actions=out[0], std=np.zeros_like(out[0]))
        mean = out.mean(axis=0)  # (B, A)
        std = np.sqrt(np.square(out - mean).mean(axis=0))  # (B, A), population std
        return Prediction(actions=mean, std=std)

    @staticmethod
    def _reduce(out: np.ndarray) -> Prediction:
        """(E, B, K) logits -> averaged probabilities, their argmax, entropy and agreement."""
        e = np.exp(out - out.max(axis=-1, keepdims=True))
        probs = (e / e.sum(axis=-1, keepdims=True)).mean(axis=0)  # (B, K)
        actions = probs.argmax(axis=-1)  # (B,) int64
        entropy = -(probs * np.log(np.maximum(probs, np.float32(1e-30)))).sum(axis=-1)  # (B,)
        agreement = (out.argmax(axis=-1) == actions).astype(np.float32).mean(axis=0)  # (B,)
        return Prediction(actions=actions, probabilities=probs, entropy=entropy, agreement=agreement)
