"""The one training loop: its optimiser, sequence windows, and a family trained through it."""

from dataclasses import dataclass, replace

import numpy as np
import pytest
import torch
from torch import nn

from learning import private_torch
from learning.algos.bc import train_bc
from learning.models import registry
from learning.models.base import Batch, FamilyConfig, PolicyModel
from learning.models.normalizer import Normalizer
from learning.train.config import TrainConfig
from learning.train.optim import FusedAdamW
from learning.train.preparation import windows
from tests.learning.test_bc import make_demos


class TestFusedAdamW:
    """The one private torch call (``torch._fused_adamw_``): fails here if torch changes it."""

    @pytest.mark.parametrize("weight_decay", [0.0, 0.1])
    def test_steps_equal_torch_adamw_fused(self, weight_decay):
        torch.manual_seed(0)
        params = [torch.randn(2, 5, 3, requires_grad=True), torch.randn(2, 1, 3, requires_grad=True)]
        reference = [p.detach().clone().requires_grad_() for p in params]
        ours = FusedAdamW(params, lr=0.01, weight_decay=weight_decay)
        theirs = torch.optim.AdamW(reference, lr=0.01, weight_decay=weight_decay, fused=True)
        for step in range(4):
            for p, r in zip(params, reference, strict=True):
                g = torch.randn_like(p) * (step + 1)
                p.grad, r.grad = g, g.clone()
            ours.step()
            theirs.step()
            assert all(p.grad is None for p in params)
        for p, r in zip(params, reference, strict=True):
            torch.testing.assert_close(p.detach(), r.detach())
        state = theirs.state[reference[0]]
        torch.testing.assert_close(ours.exp_avg[0], state["exp_avg"])
        torch.testing.assert_close(ours.exp_avg_sq[0], state["exp_avg_sq"])

    def test_a_parameter_without_grad_stays_put(self):
        params = [torch.ones(3, requires_grad=True), torch.ones(2, requires_grad=True)]
        optimizer = FusedAdamW(params, lr=0.1, weight_decay=0.0)
        params[0].grad = torch.ones(3)
        optimizer.step()
        assert not torch.equal(params[0].detach(), torch.ones(3))
        assert torch.equal(params[1].detach(), torch.ones(2))


class _Square(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, w):  # type: ignore[override]
        ctx.save_for_backward(x, w)
        return (x * w).square().sum(), x.sum().detach()

    @staticmethod
    def backward(ctx, grad, _):  # type: ignore[override]
        x, w = ctx.saved_tensors
        return grad * 2 * x * w * w, grad * 2 * x * x * w


class TestPrivateTorch:
    """``learning.private_torch``: the engine's ``run_backward`` and ``Function.apply``
    without their Python wrappers; these fail here if torch changes them."""

    def test_backward_accumulates_what_loss_backward_does(self):
        torch.manual_seed(0)
        w = torch.randn(3, 4, requires_grad=True)
        reference = w.detach().clone().requires_grad_()
        for _ in range(2):  # the second pass accumulates into the first's .grad
            x = torch.randn(5, 3)
            private_torch.backward((x @ w).tanh().sum(), torch.ones(()))
            (x @ reference).tanh().sum().backward()
        assert w.grad is not None
        torch.testing.assert_close(w.grad, reference.grad, rtol=0, atol=0)

    def test_backward_scales_by_its_gradient_and_frees_the_graph(self):
        w = torch.ones(2, requires_grad=True)
        loss = (w * 3).sum()
        private_torch.backward(loss, torch.tensor(2.0))
        assert w.grad is not None and w.grad.tolist() == [6.0, 6.0]
        with pytest.raises(RuntimeError):
            private_torch.backward(loss, torch.tensor(1.0))  # graph freed, as loss.backward() does

    def test_backward_refuses_a_loss_without_grad(self):
        with pytest.raises(RuntimeError, match="does not require grad"):
            private_torch.backward(torch.ones(()), torch.ones(()))

    def test_apply_equals_function_apply(self):
        torch.manual_seed(0)
        x, w = torch.randn(4), torch.randn(4, requires_grad=True)
        reference = w.detach().clone().requires_grad_()
        loss, metric = private_torch.apply(_Square, x, w)
        expected, expected_metric = _Square.apply(x, reference)
        assert torch.equal(loss, expected) and torch.equal(metric, expected_metric)
        assert loss.grad_fn is not None and type(loss.grad_fn) is type(expected.grad_fn)
        loss.backward()
        expected.backward()
        torch.testing.assert_close(w.grad, reference.grad, rtol=0, atol=0)

    def test_fused_adamw_is_torch_kernel(self):
        assert private_torch.fused_adamw_ is torch._fused_adamw_


class TestWindows:
    def test_history_repeats_the_first_row_and_chunks_are_masked_at_the_end(self):
        w = windows(np.array([0, 0, 0, 1, 1]), history=2, chunk=3)
        assert w.history.tolist() == [[0, 0, 0], [0, 0, 1], [0, 1, 2], [3, 3, 3], [3, 3, 4]]
        assert w.chunk.tolist() == [[0, 1, 2], [1, 2, 2], [2, 2, 2], [3, 4, 4], [4, 4, 4]]
        assert w.mask.tolist() == [
            [True, True, True], [True, True, False], [True, False, False],
            [True, True, False], [True, False, False],
        ]  # fmt: skip

    def test_rows_without_history_or_chunk_are_themselves(self):
        w = windows(np.array([3, 3, 7]), history=0, chunk=1)
        assert w.history.tolist() == [[0], [1], [2]] and w.chunk.tolist() == [[0], [1], [2]]
        assert w.mask.all()


@dataclass(frozen=True)
class WindowConfig(FamilyConfig):
    history: int = 2
    chunk_size: int = 3


class WindowModel(PolicyModel):
    """A linear chunk predictor from a window: enough to see what the loop hands a family."""

    seen: list[Batch]

    def __init__(self, spec, *, train=None, generator=None):
        super().__init__(spec, train=train, generator=generator)
        options = WindowConfig.from_dict(spec.options)
        self.history, self.chunk_size = options.history, options.chunk_size
        self.normalizer = Normalizer(observation_dim=spec.observation_dim, action=spec.action)
        n_in, act = self.normalizer.input_dim, spec.action.dim
        self.linear = nn.Linear(n_in * (self.history + 1), act * self.chunk_size)
        with torch.no_grad():  # from the generator, so the same seed gives the same model
            for p in self.linear.parameters():
                p.uniform_(-0.1, 0.1, generator=generator)
        self.seen = []

    def loss(self, batch):
        self.seen.append(batch)
        e, b = batch.observations.shape[:2]
        pred = self.linear(batch.observations.reshape(e, b, -1)).view(e, b, self.chunk_size, -1)
        err = ((pred - batch.actions).abs().mean(-1) * batch.mask).sum() / batch.mask.sum()
        return err * e, {"loss": err.detach()}

    def serve(self, observations, goals=None, history=None, generator=None, images=None, image_history=None):
        window = torch.cat([history, observations[:, None]], 1)
        x = self.normalizer.inputs(window).reshape(len(observations), -1)
        chunks = self.linear(x).view(len(observations), self.chunk_size, -1)
        return {"actions": self.normalizer.to_env(chunks[:, 0])}


@pytest.fixture
def window_family(monkeypatch):
    monkeypatch.setitem(registry.FAMILIES, "window", registry.Family(WindowConfig, WindowModel))


def interrupted_and_resumed(config, demos, epoch=2):
    """Training stopped after ``epoch`` (by an exception), then resumed from its last checkpoint."""
    saved = []

    def stop(metrics, state):
        saved.append(state.to_bytes())
        if metrics.epoch == epoch:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_bc(config, demos, on_epoch=stop)
    return train_bc(config, demos, resume=saved[-1])


class TestAFamilyThroughTheLoop:
    def test_windows_reach_the_loss_and_the_family_learns(self, window_family):
        demos = make_demos("continuous", episodes=6, steps=40)
        config = TrainConfig.from_dict(
            {"policy_type": "window", "history": 2, "chunk_size": 3, "epochs": 30, "batch_size": 32,
             "hidden_dims": [8], "lr": 0.01}
        )  # fmt: skip
        result = train_bc(config, demos)
        model = result.policy.model
        batch = model.seen[0]
        assert batch.observations.shape == (1, 32, 3, 6) and batch.actions.shape == (1, 32, 3, 3)
        assert batch.mask.shape == (1, 32, 3) and batch.mask.dtype == torch.bool
        assert not batch.mask.all() and batch.mask[..., 0].all()  # chunks run past episode ends
        history = result.history
        assert history[-1]["train_loss"] < 0.8 * history[0]["train_loss"]
        assert history[-1]["val_loss"] is not None
        assert result.policy.spec.policy_type == "window"
        assert result.policy.spec.options == {"history": 2, "chunk_size": 3}

    def test_a_history_policy_checks_the_history_it_is_given(self, window_family):
        demos = make_demos("continuous", episodes=3, steps=20)
        config = TrainConfig.from_dict({"policy_type": "window", "epochs": 1, "hidden_dims": [4]})
        policy = train_bc(config, demos).policy
        obs = demos.observations[:4]
        with pytest.raises(ValueError, match="history: this policy needs the last 2"):
            policy.predict(obs)
        with pytest.raises(ValueError, match=r"history: expected shape \(4, 2, 6\)"):
            policy.predict(obs, history=np.zeros((4, 3, 6)))
        p = policy.predict(obs, history=np.zeros((4, 2, 6), np.float32))
        assert p.actions.shape == (4, 3)

    def test_resume_is_bit_identical_for_a_family(self, window_family):
        demos = make_demos("continuous", episodes=4, steps=30)
        config = TrainConfig.from_dict({"policy_type": "window", "epochs": 4, "hidden_dims": [4]})
        full = train_bc(config, demos)
        resumed = interrupted_and_resumed(config, demos)
        for a, b in zip(full.policy.model.parameters(), resumed.policy.model.parameters(), strict=True):
            assert torch.equal(a, b)

        def numbers(history):
            return [{k: v for k, v in h.items() if k != "samples_per_s"} for h in history]

        assert numbers(resumed.history) == numbers(full.history)


class TestTrainingLength:
    """Each family's default length (``FamilyConfig.TRAINING``) and why training stopped."""

    @pytest.mark.parametrize("policy_type", ["gmm", "diffusion"])
    def test_a_family_with_a_length_of_its_own_gets_it_unless_the_request_chooses(self, policy_type):
        training = registry.get_family(policy_type).config.TRAINING
        default = TrainConfig.from_dict({"policy_type": policy_type})
        assert (default.epochs, default.max_steps) == (training["epochs"], None) != (100, None)
        assert not default.keep_best or default.val_split == 0  # the last weights
        by_epochs = TrainConfig.from_dict({"policy_type": policy_type, "epochs": 7})
        assert by_epochs.max_steps is None and by_epochs.epochs == 7
        by_steps = TrainConfig.from_dict({"policy_type": policy_type, "max_steps": 9})
        assert (by_steps.max_steps, by_steps.epochs) == (9, 100)
        for asks in ({"keep_best": True}, {"early_stopping_patience": 3}):  # validation it asks for
            config = TrainConfig.from_dict({"policy_type": policy_type, **asks})
            assert config.keep_best is True and config.val_split == 0.1

    def test_mlp_keeps_the_presets_epochs(self):
        config = TrainConfig.from_dict({"policy_type": "mlp"})
        assert (config.epochs, config.max_steps, config.keep_best) == (100, None, True)

    def test_keep_best_false_keeps_the_last_epoch_and_still_validates(self):
        config = TrainConfig(hidden_dims=(16,), batch_size=32, epochs=12, lr=0.3, keep_best=False)
        result = train_bc(config, make_demos(episodes=10, steps=20))
        val = [h["val_loss"] for h in result.history]
        assert result.best_epoch == 12 and result.best_val_loss == val[-1] != min(val)
        assert result.notes[-1].endswith("kept the last epoch (keep_best false)")
        best = train_bc(replace(config, keep_best=True), make_demos(episodes=10, steps=20))
        assert best.best_epoch == 1 + int(np.argmin(val))  # the same run, the best epoch kept

    @pytest.mark.parametrize(
        ("length", "reason"),
        [
            ({"epochs": 3}, "all 3 epochs"),
            ({"max_steps": 5}, "the step budget (max_steps 5)"),
            (
                {"epochs": 200, "early_stopping_patience": 1, "lr": 0.3},
                "early stopping: no better validation loss for 1",
            ),
        ],
    )
    def test_the_notes_say_why_training_stopped_and_which_epoch_is_kept(self, length, reason):
        config = TrainConfig(hidden_dims=(16,), batch_size=32, **length)
        result = train_bc(config, make_demos(episodes=10, steps=20))
        last = result.notes[-1]
        assert last.startswith(f"stopped after epoch {len(result.history)} (step {result.steps}): {reason}")
        assert last.endswith(f"kept epoch {result.best_epoch}")

    def test_a_family_that_selects_reports_its_validation_selection(self):
        config = TrainConfig.from_dict(
            {
                "policy_type": "gmm",
                "hidden_dims": [16],
                "epochs": 30,
                "early_stopping_patience": 2,
                "keep_best": True,
                "lr": 0.05,
            }
        )
        result = train_bc(config, make_demos(episodes=10, steps=20))
        selection = [h["val_selection"] for h in result.history]
        assert result.best_epoch == 1 + int(np.argmin(selection))
        assert len(result.history) == result.best_epoch + 2 < 30
        assert "no better validation selection for 2 epochs" in result.notes[-1]


class TestWeightAverage:
    """``ema_decay``: the stored weights are the moving average of the trained ones."""

    def test_the_average_follows_the_weights_by_its_decay_and_resumes_exactly(self):
        demos = make_demos(episodes=10, steps=20)
        base = TrainConfig(hidden_dims=(16,), batch_size=32, epochs=4, lr=0.01, keep_best=False)
        raw, same = train_bc(base, demos), train_bc(replace(base, ema_decay=0.0), demos)
        for a, b in zip(raw.policy.model.parameters(), same.policy.model.parameters(), strict=True):
            assert torch.equal(a, b)  # decay 0: the average is the weights themselves
        config = replace(base, ema_decay=0.9)
        full = train_bc(config, demos)
        resumed = interrupted_and_resumed(config, demos)
        for a, b, r in zip(
            full.policy.model.parameters(),
            resumed.policy.model.parameters(),
            raw.policy.model.parameters(),
            strict=True,
        ):
            assert torch.equal(a, b) and not torch.equal(a, r)
