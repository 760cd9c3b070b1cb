"""EnsembleMLP (batched members, hand-written backward), the MLPLoss kernel, MLPPolicy."""

import pytest
import torch

from learning.data.demonstrations import ActionSpec
from learning.models.base import Batch
from learning.models.mlp import EnsembleMLP, MLPPolicy, reduce_ensemble
from learning.spec import PolicySpec
from learning.train.config import TrainConfig


def make_mlp(members=3, in_dim=5, out_dim=4, hidden=(8, 6), activation="relu", seed=0):
    return EnsembleMLP(
        ensemble_size=members,
        input_dim=in_dim,
        output_dim=out_dim,
        hidden_dims=hidden,
        activation=activation,
        generator=torch.Generator().manual_seed(seed),
    ).double()


class TestEnsembleMLP:
    @pytest.mark.parametrize("members", [1, 4])
    @pytest.mark.parametrize("hidden", [(), (7,), (8, 6, 5)])
    def test_output_shape(self, members, hidden):
        mlp = make_mlp(members=members, hidden=hidden)
        assert mlp(torch.randn(members, 11, 5, dtype=torch.float64)).shape == (members, 11, 4)
        assert mlp(torch.randn(11, 5, dtype=torch.float64)).shape == (members, 11, 4)

    def test_shared_input_equals_each_member_alone(self):
        mlp = make_mlp(members=3)
        x = torch.randn(9, 5, dtype=torch.float64)
        batched = mlp(x)  # (E, B, out)
        for e in range(3):
            h = x
            for k in range(mlp.num_layers - 1):
                h = torch.relu(h @ mlp.weights[k][e] + mlp.biases[k][e])
            single = h @ mlp.weights[-1][e].T + mlp.biases[-1][e]
            torch.testing.assert_close(batched[e], single)

    def test_members_differ_by_initialisation(self):
        mlp = make_mlp(members=2)
        for w in mlp.weights:
            assert not torch.equal(w[0], w[1])
        out = mlp(torch.randn(4, 5, dtype=torch.float64))
        assert not torch.allclose(out[0], out[1])

    @pytest.mark.parametrize("activation", ["relu", "tanh", "elu"])
    @pytest.mark.parametrize("members,hidden", [(1, (8, 6)), (3, (8, 6)), (2, ()), (2, (9,))])
    @pytest.mark.parametrize("dropout", [False, True])
    def test_backward_matches_autograd(self, activation, members, hidden, dropout):
        torch.manual_seed(1)
        mlp = make_mlp(members=members, hidden=hidden, activation=activation)
        x = torch.randn(members, 13, 5, dtype=torch.float64)
        masks = None
        if dropout and hidden:
            masks = [(torch.rand(members, 13, h) > 0.3).double() / 0.7 for h in hidden]
        upstream = torch.randn(members, 13, 4, dtype=torch.float64)

        (mlp(x, dropout_masks=masks) * upstream).sum().backward()
        expected = [p.grad.clone() for p in [*mlp.weights, *mlp.biases]]

        with torch.no_grad():
            cache = ([], [])
            mlp(x, dropout_masks=masks, cache=cache)
            weight_grads, bias_grads, _ = mlp.backward(upstream, cache, masks)
        for got, want in zip(weight_grads + bias_grads, expected, strict=True):
            torch.testing.assert_close(got, want)

    def test_rejects_unknown_activation(self):
        with pytest.raises(ValueError, match="activation"):
            make_mlp(activation="gelu")


def continuous_net(**kw):
    action = ActionSpec("continuous", dim=2, low=[-1.0, -2.0], high=[1.0, 3.0])
    return MLPPolicy(PolicySpec(observation_dim=6, action=action, hidden_dims=(8,), **kw))


def kernel_case(kind, members, hidden, activation, bounded=False):
    """An MLPPolicy in float64 with non-trivial normalisation, and a batch for its loss."""
    torch.manual_seed(2)
    if kind == "discrete":
        action = ActionSpec("discrete", 1, 4)
    else:
        action = ActionSpec("continuous", dim=3, low=[-1.0, -2.0, 0.0], high=[1.0, 3.0, 0.5])
    spec = PolicySpec(
        observation_dim=5, action=action, hidden_dims=hidden, activation=activation,
        ensemble_size=members, bound_actions=bounded,
    )  # fmt: skip
    model = MLPPolicy(spec, generator=torch.Generator().manual_seed(0)).double()
    if kind == "continuous":
        model.normalizer.action_mean.copy_(torch.tensor([0.1, 0.2, 0.3]))
        model.normalizer.action_std.copy_(torch.tensor([0.5, 1.5, 0.2]))
    x = torch.randn(members, 11, 5, dtype=torch.float64)
    if kind == "discrete":
        y = torch.randint(4, (members, 11, 1))
    else:
        y = torch.randn(members, 11, 3, dtype=torch.float64)
    return model, x, y


def reference_loss(model, x, y, masks, reg):
    """The MLP family's loss written with plain autograd ops (what MLPLoss must equal)."""
    z = model.mlp(x, dropout_masks=masks)  # (E, B, out)
    size, width = z.shape[1], z.shape[2]
    if model.discrete:
        logp = torch.log_softmax(z, dim=-1)
        nll = -logp.gather(-1, y).sum()
        mean = nll / y.numel()
        penalty = z.square().sum() / (width * size)
        return nll / size + reg * penalty, mean
    s, _ = model.normalizer.standardized(z)
    sse = (s - y).square().sum()
    return sse / (size * width) + reg * s.square().sum() / (size * width), sse / (s.numel())


class TestMLPLossKernel:
    """``MLPLoss`` (hand-written forward and backward) against plain autograd."""

    @pytest.mark.parametrize(
        "kind,bounded", [("discrete", False), ("continuous", False), ("continuous", True)]
    )
    @pytest.mark.parametrize("activation", ["relu", "tanh", "elu"])
    @pytest.mark.parametrize("members,hidden", [(1, (8, 6)), (3, (8, 6)), (2, ()), (2, (9,))])
    @pytest.mark.parametrize("dropout", [0.0, 0.3])
    @pytest.mark.parametrize("reg", [0.0, 0.05])
    def test_loss_and_gradients_match_autograd(
        self, kind, bounded, activation, members, hidden, dropout, reg
    ):
        model, x, y = kernel_case(kind, members, hidden, activation, bounded)
        model.train_config = TrainConfig(hidden_dims=hidden, dropout=dropout, action_reg_coef=reg)
        params = [*model.mlp.weights, *model.mlp.biases]
        gen_a, gen_b = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
        x_a = x.clone().requires_grad_()
        loss, metrics = model.loss(Batch(x_a, y, None, gen_a))
        upstream = torch.tensor(1.7, dtype=torch.float64)
        got = torch.autograd.grad(loss * upstream, [*params, x_a])

        masks = model._dropout_masks(Batch(x, y, None, gen_b))
        x_b = x.clone().requires_grad_()
        want_loss, want_mean = reference_loss(model, x_b, y, masks, reg)
        want = torch.autograd.grad(want_loss * upstream, [*params, x_b])
        torch.testing.assert_close(loss, want_loss)
        torch.testing.assert_close(metrics["loss"], want_mean)
        for g, w in zip(got, want, strict=True):
            torch.testing.assert_close(g, w)
        if kind == "discrete":
            z = model.mlp(x, dropout_masks=masks)
            hits = (z.argmax(-1, keepdim=True) == y).double().mean()
            torch.testing.assert_close(metrics["accuracy"].double().mean(), hits)  # per row, or reduced

    @pytest.mark.parametrize("kind", ["discrete", "continuous"])
    def test_validation_loss_is_the_training_loss_without_dropout(self, kind):
        model, x, y = kernel_case(kind, 2, (8,), "relu")
        model.train_config = TrainConfig(hidden_dims=(8,), action_reg_coef=0.1)
        _, train = model.loss(Batch(x, y, None, torch.Generator()))
        _, val = model.loss(Batch(x, y, None, None, training=False))
        torch.testing.assert_close(val["loss"], train["loss"])

    def test_parameters_change_after_one_step(self):
        from learning.train.optim import FusedAdamW

        model, x, y = kernel_case("continuous", 2, (8,), "tanh")
        model.train_config = TrainConfig(hidden_dims=(8,))
        before = [p.detach().clone() for p in model.parameters()]
        optimizer = FusedAdamW(list(model.parameters()), lr=0.01, weight_decay=0.0)
        loss, _ = model.loss(Batch(x, y, None, torch.Generator()))
        loss.backward()
        optimizer.step()
        for b, p in zip(before, model.parameters(), strict=True):
            assert not torch.equal(b, p)
            assert p.grad is None


class TestMLPPolicy:
    def test_mask_and_goal_form_the_input(self):
        net = continuous_net(observation_mask=(1, 4), goal_dims=(0, 5))
        assert net.normalizer.input_dim == 4 + 2
        obs, goals = torch.randn(3, 6), torch.randn(3, 2)
        x = net.normalizer.inputs(obs, goals)
        torch.testing.assert_close(x, torch.cat([obs[:, [0, 2, 3, 5]], goals], 1))

    def test_normalisation_buffers_are_applied(self):
        net = continuous_net()
        net.normalizer.input_mean.fill_(2.0)
        net.normalizer.input_std.fill_(4.0)
        obs = torch.randn(3, 6)
        torch.testing.assert_close(net.normalizer.inputs(obs), (obs - 2.0) / 4.0)

    def test_outputs_are_destandardised(self):
        net = continuous_net()
        norm = net.normalizer
        norm.action_mean.copy_(torch.tensor([10.0, -5.0]))
        norm.action_std.copy_(torch.tensor([2.0, 0.5]))
        z = torch.randn(1, 4, 2)
        torch.testing.assert_close(net.head(z), z * norm.action_std + norm.action_mean)

    def test_bounded_actions_stay_in_the_box(self):
        net = continuous_net(bound_actions=True)
        a = net.head(torch.randn(2, 100, 2) * 50)
        assert (a[..., 0] >= -1).all() and (a[..., 0] <= 1).all()
        assert (a[..., 1] >= -2).all() and (a[..., 1] <= 3).all()

    def test_bounded_standardised_head_and_its_derivative(self):
        net = continuous_net(bound_actions=True).double()
        norm = net.normalizer
        norm.action_mean.copy_(torch.tensor([0.2, 0.3]))
        norm.action_std.copy_(torch.tensor([0.5, 2.0]))
        z = torch.randn(2, 5, 2, dtype=torch.float64, requires_grad=True)
        s, ds_dz = norm.standardized(z)
        torch.testing.assert_close(s, (net.head(z) - norm.action_mean) / norm.action_std)
        (grad,) = torch.autograd.grad(s.sum(), z)
        torch.testing.assert_close(ds_dz, grad)

    def test_discrete_outputs_logits(self):
        spec = PolicySpec(
            observation_dim=3, action=ActionSpec("discrete", 1, 5), hidden_dims=(4,), ensemble_size=2
        )
        net = MLPPolicy(spec)
        assert net(torch.randn(7, 3)).shape == (2, 7, 5)


class TestReduceEnsemble:
    def test_continuous_mean_and_population_std(self):
        out = torch.tensor([[[1.0, 2.0]], [[3.0, 2.0]]])  # (E=2, B=1, A=2)
        r = reduce_ensemble(out, discrete=False)
        torch.testing.assert_close(r["actions"], torch.tensor([[2.0, 2.0]]))
        torch.testing.assert_close(r["std"], torch.tensor([[1.0, 0.0]]))

    def test_single_member_has_zero_std(self):
        r = reduce_ensemble(torch.randn(1, 4, 3), discrete=False)
        assert torch.equal(r["std"], torch.zeros(4, 3))

    def test_discrete_probabilities_entropy_agreement(self):
        logits = torch.tensor([[[5.0, 0.0]], [[5.0, 0.0]], [[0.0, 1.0]]])  # 2 of 3 pick 0
        r = reduce_ensemble(logits, discrete=True)
        assert r["actions"].tolist() == [0]
        torch.testing.assert_close(r["probabilities"].sum(-1), torch.ones(1))
        torch.testing.assert_close(r["agreement"], torch.tensor([2 / 3]))
        p = r["probabilities"][0]
        torch.testing.assert_close(r["entropy"][0], -(p * p.log()).sum())
