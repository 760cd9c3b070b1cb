"""EnsembleMLP (batched members, hand-written backward) and PolicyNetwork."""

import pytest
import torch

from learning.data.demonstrations import ActionSpec
from learning.models.mlp import EnsembleMLP, MLPPolicy, reduce_ensemble
from learning.serving.policy import PolicySpec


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

        weight_grads = [torch.full_like(w, float("nan")) for w in mlp.weights]
        bias_grads = [torch.full_like(b, float("nan")) for b in mlp.biases]
        with torch.no_grad():
            cache = ([], [])
            mlp(x, dropout_masks=masks, cache=cache)
            mlp.backward(upstream, cache, weight_grads, bias_grads, masks)
        for got, want in zip(weight_grads + bias_grads, expected, strict=True):
            torch.testing.assert_close(got, want)

    def test_rejects_unknown_activation(self):
        with pytest.raises(ValueError, match="activation"):
            make_mlp(activation="gelu")


def continuous_net(**kw):
    action = ActionSpec("continuous", dim=2, low=[-1.0, -2.0], high=[1.0, 3.0])
    return MLPPolicy(PolicySpec(observation_dim=6, action=action, hidden_dims=(8,), **kw))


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
