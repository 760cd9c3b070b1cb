"""Training on another device, checked without one: ``BCSERVE_DEVICE`` resolution, and every
family's training step run on torch's ``meta`` device under an audit of every aten op.

The ``meta`` device stands in for CUDA: it is a second device that this CPU build of torch
has (tensors with shapes and no data), so the training loop takes its non-CPU path (the model,
optimiser state and the step's draws moved there, the data gathered on the CPU and copied
over). Its kernels do not check devices consistently (``bmm`` of a meta and a CPU tensor
answers on the CPU), so ``DeviceAudit``, a dispatch mode that sees every op of the forward,
the backward and the optimiser, checks what a CUDA kernel would refuse: tensors of two
devices in one op, a random draw into a device tensor from anything but the trainer's device
stream (or into a CPU tensor from it), and, inside the step, copies from the host. A data-
dependent read (``.item()``: a per-step GPU sync) raises on meta by itself. FakeTensorMode
with fake ``cuda`` tensors cannot do this on a CPU build: autograd records each input's
device stream (``InputMetadata``) through the CUDA device guard, which a CPU build lacks
("PyTorch is not linked with support for cuda devices"), and ``Tensor.to("cuda")`` of a fake
tensor fails the same way.
"""

import traceback

import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

from app.config import Settings
from learning.algos.bc import train_bc
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.models import diffusion, mlp
from learning.models.base import Batch
from learning.runtime import DeviceUnavailable, resolve_device
from learning.serving.policy import Policy
from learning.train import preparation
from learning.train.config import TrainConfig
from learning.train.loop import Trainer

STAND_IN = torch.device("meta")
"""The device the audit trains on in place of a GPU."""
DEVICE_SEED = 987_654_321
"""Seed of the CPU generator standing in for the trainer's device stream (a meta generator
cannot be made); the audit recognises the stream by it."""
SEED = 3
"""The training config's seed: the CPU stream (``Trainer.generator``)."""
COPIES = {torch.ops.aten._to_copy.default, torch.ops.aten.copy_.default}


class DeviceProblem(AssertionError):
    """An op that would fail, or copy from the host per step, on a real accelerator."""


class DeviceAudit(TorchDispatchMode):
    """Raises ``DeviceProblem`` at the first op that would fail, or copy from the host inside the
    step, on a real accelerator (see the module docstring), naming the op, its tensors and
    the ``learning`` code that called it; counts the ops and records draws from the global RNG."""

    def __init__(self) -> None:
        super().__init__()
        self.unseeded: list[str] = []
        """Draws from the global RNG (not a device error: not resumable bit for bit)."""
        self.in_step = False
        self.ops = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
        kwargs = kwargs or {}
        leaves = tree_leaves((args, kwargs))
        inputs = [t for t in leaves if isinstance(t, torch.Tensor)]
        devices = {t.device.type for t in inputs} | {
            torch.device(d).type for d in [kwargs.get("device")] if d is not None
        }
        if func in COPIES:
            if self.in_step and "cpu" in {t.device.type for t in inputs} and STAND_IN.type in devices:
                self._fail(func, "a host-to-device copy inside the step", inputs)
        elif len(devices) > 1:
            self._fail(func, f"tensors on {sorted(devices)}", inputs)
        out = func(*args, **kwargs)
        self.ops += 1
        if any("Generator" in str(a.type) for a in func._schema.arguments):
            outputs = [t for t in tree_leaves(out) if isinstance(t, torch.Tensor)]
            where = {t.device.type for t in outputs or inputs}
            generators = [g for g in leaves if isinstance(g, torch.Generator)]
            if not generators:
                self.unseeded.append(f"{func} on {sorted(where)}")
            for g in generators:
                device_stream = g.initial_seed() == DEVICE_SEED
                if STAND_IN.type in where and not device_stream:
                    self._fail(func, "a device tensor drawn from a CPU generator", inputs)
                if "cpu" in where and device_stream:
                    self._fail(func, "a CPU tensor drawn from the device stream", inputs)
        return out

    @staticmethod
    def _fail(func, what: str, inputs: list[torch.Tensor]) -> None:  # type: ignore[no-untyped-def]
        tensors = [(t.device.type, tuple(t.shape)) for t in inputs]
        frames = [f for f in traceback.extract_stack() if "/learning/" in f.filename][-3:]
        where = "; ".join(f"{f.filename.split('/learning/')[-1]}:{f.lineno} {f.line}" for f in frames)
        raise DeviceProblem(f"{func}: {what}: {tensors} at {where}")


def demos(kind: str = "continuous", *, cameras: bool = False) -> Demonstrations:
    rng = np.random.default_rng(0)
    t = 240
    if kind == "discrete":
        actions, spec = rng.integers(0, 3, size=t), ActionSpec("discrete", dim=1, num_actions=3)
    else:
        actions = rng.normal(size=(t, 2)).astype(np.float32)
        spec = ActionSpec("continuous", dim=2, low=[-3.0, -3.0], high=[3.0, 3.0])
    images = {"top": rng.integers(0, 255, size=(t, 12, 12, 3), dtype=np.uint8)} if cameras else {}
    return Demonstrations(
        observations=rng.normal(size=(t, 4)).astype(np.float32),
        actions=actions,
        episode_ids=np.repeat(np.arange(8), t // 8),
        action_spec=spec,
        images=images,
    )


CASES = {
    "mlp": (
        "continuous",
        False,
        dict(
            dropout=0.2,
            ensemble_size=2,
            noise_injection_std=0.1,
            action_reg_coef=0.01,
            bound_actions=True,
            ema_decay=0.9,
        ),
    ),
    "mlp-discrete": ("discrete", False, dict(dropout=0.2, ensemble_size=2, action_reg_coef=0.01)),
    "mlp-mask": ("continuous", False, dict(observation_mask=(1,), noise_injection_std=0.1)),
    "gmm": ("continuous", False, dict(policy_type="gmm", dropout=0.1, ensemble_size=2, val_split=0.25)),
    "act": ("continuous", False, dict(policy_type="act", cvae=True, history=2, chunk_size=3)),
    "act-one-step": ("continuous", False, dict(policy_type="act", chunk_size=1, history=1)),
    "act-dropout": ("continuous", False, dict(policy_type="act", dropout=0.1, num_modes=1, loss="l1")),
    "diffusion": ("continuous", False, dict(policy_type="diffusion", horizon=3, history=1, sampling_steps=3)),
    "diffusion-unbounded": ("continuous", False, dict(policy_type="diffusion", horizon=2, history=0)),
    "mlp-camera": ("continuous", True, dict(random_shift=2, noise_injection_std=0.1)),
    "gmm-camera": ("continuous", True, dict(policy_type="gmm", random_shift=2, val_split=0.25)),
    "act-camera": ("continuous", True, dict(policy_type="act", chunk_size=2, history=1, random_shift=2)),
    "diffusion-camera": (
        "continuous",
        True,
        dict(
            policy_type="diffusion",
            horizon=2,
            history=1,
            sampling_steps=2,
            random_shift=2,
        ),
    ),
}


def case_config(name: str) -> tuple[TrainConfig, Demonstrations]:
    kind, cameras, options = CASES[name]
    base = dict(hidden_dims=(16, 16), batch_size=16, max_steps=3, val_split=0.25, seed=SEED)
    data = demos(kind, cameras=cameras)
    if name == "diffusion-unbounded":
        data = Demonstrations(
            observations=data.observations,
            actions=data.actions,
            episode_ids=data.episode_ids,
            action_spec=ActionSpec("continuous", dim=2),
        )
    return TrainConfig.from_dict({**base, **options}), data


def audited_steps(config: TrainConfig, data: Demonstrations, monkeypatch) -> DeviceAudit:  # type: ignore[no-untyped-def]
    """Two training steps and a validation pass of ``config`` on the stand-in device, audited."""
    stand_in_stream = torch.Generator().manual_seed(DEVICE_SEED)
    # diffusion's validation reseeds a stream on the batch's device per batch
    monkeypatch.setattr(diffusion, "device_generator", lambda device, seed: stand_in_stream)
    generator = torch.Generator().manual_seed(config.seed)
    _, model, prepared = preparation.prepare(config, data, (), generator)
    audit = DeviceAudit()
    with audit:
        trainer = Trainer(
            config, model, prepared, generator, "", device=STAND_IN, step_generator=stand_in_stream
        )
        assert all(p.device == STAND_IN for p in model.parameters())
        model.train()
        for batch in trainer._batches(2):  # the data is gathered on the CPU and copied over
            assert batch.observations.device == STAND_IN and batch.actions.device == STAND_IN
            audit.in_step = True
            metrics = trainer._train_step(batch)
            audit.in_step = False
            assert all(m.device == STAND_IN for m in metrics.values())
        if prepared.val_x is not None:
            assert all(m.device == STAND_IN for m in trainer._evaluate().values())
    return audit


@pytest.mark.parametrize("name", sorted(CASES))
def test_every_family_trains_on_another_device_without_touching_the_cpu(name, monkeypatch):
    config, data = case_config(name)
    audit = audited_steps(config, data, monkeypatch)
    assert audit.ops > 100  # the audit saw the step (forward, backward, optimiser)
    if name != "act-dropout":  # nn.Dropout in act's transformer draws from the global RNG
        assert audit.unseeded == []


def test_the_audit_catches_a_cpu_tensor_in_a_device_step(monkeypatch):
    """The old dropout masks (``torch.empty(...)`` without a device) fail the audit."""

    def cpu_masks(self, batch: Batch):  # type: ignore[no-untyped-def]
        members, size = batch.observations.shape[:2]
        return [torch.empty(members, size, h).bernoulli_(0.8, generator=batch.generator) for h in (16, 16)]

    monkeypatch.setattr(mlp.MLPPolicy, "_dropout_masks", cpu_masks)
    config, data = case_config("mlp")
    with pytest.raises(DeviceProblem, match=r"bernoulli_.*a CPU tensor drawn from the device stream"):
        audited_steps(config, data, monkeypatch)


def test_the_audit_catches_a_host_copy_and_a_cpu_stream_in_the_step(monkeypatch):
    """A CPU-made tensor moved over per step, and noise drawn from the CPU stream on the device."""
    config, data = case_config("diffusion")
    original = diffusion.time_features

    def host_features(t, steps):  # type: ignore[no-untyped-def]
        return original(t, steps) + torch.zeros(diffusion.TIME_FEATURES).to(t.device)

    monkeypatch.setattr(diffusion, "time_features", host_features)
    with pytest.raises(DeviceProblem, match=r"_to_copy.*a host-to-device copy inside the step"):
        audited_steps(config, data, monkeypatch)
    monkeypatch.setattr(diffusion, "time_features", original)

    def cpu_stream_noise(self, x):  # type: ignore[no-untyped-def]
        noise = torch.randn(x.shape, generator=self.generator, device=x.device)
        return x + noise

    monkeypatch.setattr(Trainer, "_inject_noise", cpu_stream_noise)
    with pytest.raises(DeviceProblem, match=r"randn.*a device tensor drawn from a CPU generator"):
        audited_steps(config, data, monkeypatch)


def test_the_audit_catches_a_cpu_constant_mixed_into_a_device_op(monkeypatch):
    """The old action-box bounds of diffusion's sampler (CPU tensors, not buffers) fail it."""
    config, data = case_config("diffusion")
    original = diffusion.DiffusionModel.sample

    def cpu_box(self, condition, generator):  # type: ignore[no-untyped-def]
        low = torch.full((self.action_dim,), -diffusion.CLIP)
        return original(self, condition, generator).clamp(low, -low)

    monkeypatch.setattr(diffusion.DiffusionModel, "sample", cpu_box)
    with pytest.raises(DeviceProblem, match=r"clamp.*tensors on \['cpu', 'meta'\]"):
        audited_steps(config, data, monkeypatch)


def test_a_cpu_run_is_noted_and_its_policy_is_on_the_cpu():
    config, data = case_config("mlp")
    result = train_bc(config, data, device="cpu")
    assert "trained on cpu" in result.notes
    assert all(p.device.type == "cpu" for p in result.policy.model.parameters())


class TestResolveDevice:
    def test_auto_is_the_cpu_without_cuda_and_cuda_with_it(self, monkeypatch):
        monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
        assert resolve_device("auto") == torch.device("cpu")
        monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
        assert resolve_device("auto") == torch.device("cuda", 0)
        assert resolve_device("cpu") == torch.device("cpu")

    def test_an_explicit_cuda_without_one_is_an_error_not_a_fallback(self, monkeypatch):
        monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
        for setting in ("cuda", "cuda:1"):
            with pytest.raises(DeviceUnavailable, match=f"BCSERVE_DEVICE={setting}: no CUDA device"):
                resolve_device(setting)

    def test_a_cuda_index_beyond_the_devices_is_an_error(self, monkeypatch):
        monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
        monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
        assert resolve_device("cuda:1") == torch.device("cuda", 1)
        with pytest.raises(DeviceUnavailable, match="sees 2 CUDA device"):
            resolve_device("cuda:2")

    @pytest.mark.parametrize("setting", ["gpu", "cuda:", "cuda:x", "mps", "CPU"])
    def test_the_setting_is_validated(self, setting, monkeypatch):
        with pytest.raises(ValueError, match="auto, cpu, cuda or cuda:N"):
            resolve_device(setting)
        monkeypatch.setenv("BCSERVE_DEVICE", setting)
        with pytest.raises(ValueError, match="auto, cpu, cuda or cuda:N"):
            Settings()

    def test_the_default_setting_is_auto(self, monkeypatch):
        monkeypatch.delenv("BCSERVE_DEVICE", raising=False)
        assert Settings().device == "auto"


CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device: the meta audit stands in")


@CUDA
@pytest.mark.parametrize("name", sorted(CASES))
def test_on_cuda_every_family_trains_and_its_artifact_serves_on_the_cpu(name):
    """Not run where this was written (no GPU): the audit's cases for real on ``cuda``."""
    trains_and_serves_on_the_cpu(name, "cuda")


@CUDA
@pytest.mark.parametrize("name", ["mlp", "act-camera"])
def test_on_cuda_a_checkpoint_resumes_on_cuda_and_on_the_cpu(name):
    """Not run where this was written (no GPU)."""
    resumes_here_and_on_the_cpu(name, "cuda")


def trains_and_serves_on_the_cpu(name: str, device: str) -> None:
    """Trained on ``device``: noted, the policy on the CPU, its stored artifact predicts the same."""
    config, data = case_config(name)
    result = train_bc(config, data, device=device)
    assert any(note.startswith(f"trained on {device}") for note in result.notes), result.notes
    assert all(t.device.type == "cpu" for t in result.policy.model.state_dict().values())
    served = Policy.from_files(*result.policy.to_files())
    obs = data.observations[:5]
    images = {cam: frames[:5] for cam, frames in data.images.items()} or None
    history = image_history = None
    if length := result.policy.model.history:
        history = np.repeat(obs[:, None], length, axis=1)
        if images:
            image_history = {cam: np.repeat(f[:, None], length, axis=1) for cam, f in images.items()}
    a, b = (
        p.predict(obs, history=history, images=images, image_history=image_history, seed=0).actions
        for p in (served, result.policy)
    )
    assert np.array_equal(a, b)


def resumes_here_and_on_the_cpu(name: str, device: str) -> None:
    """A checkpoint of ``device`` (CPU tensors) resumes there to the uninterrupted run's weights
    (within float tolerance: CUDA kernels need not be deterministic) and on a CPU worker."""
    config, data = case_config(name)
    config = TrainConfig.from_dict({**config.to_dict(), "max_steps": None, "epochs": 3})
    full = train_bc(config, data, device=device)
    saved: dict = {}

    class Stop(Exception):
        pass

    def stop_after_two(metrics, state) -> None:  # type: ignore[no-untyped-def]
        if metrics.epoch == 2:
            saved["bytes"] = state.to_bytes()
            raise Stop

    with pytest.raises(Stop):
        train_bc(config, data, device=device, on_epoch=stop_after_two)
    resumed = train_bc(config, data, device=device, resume=saved["bytes"])
    expected = full.policy.model.state_dict()
    for key, value in resumed.policy.model.state_dict().items():
        torch.testing.assert_close(value, expected[key], rtol=1e-4, atol=1e-5)
    on_cpu = train_bc(config, data, device="cpu", resume=saved["bytes"])
    assert on_cpu.steps == full.steps and "trained on cpu" in on_cpu.notes


@pytest.mark.parametrize("name", ["mlp", "act-camera", "diffusion-camera"])
def test_the_cuda_checks_pass_on_the_cpu(name):
    """What the CUDA tests check, run here on the CPU (so that they are known to be right)."""
    trains_and_serves_on_the_cpu(name, "cpu")
    if name != "diffusion-camera":
        resumes_here_and_on_the_cpu(name, "cpu")
