"""The gmm, act and diffusion modules on their own: shapes, learning, seeded sampling, options."""

import pytest
import torch

from learning.data.demonstrations import ActionSpec
from learning.models.act import ACTConfig, ACTModel
from learning.models.base import Batch
from learning.models.diffusion import DiffusionConfig, DiffusionModel
from learning.models.gmm import GMMConfig, GMMModel
from learning.models.mlp import MLPConfig
from learning.spec import PolicySpec
from learning.train.config import TrainConfig

OBS, ACT, B = 5, 2, 16


def spec(policy_type, options, **extra):
    return PolicySpec(
        observation_dim=OBS,
        action=ActionSpec("continuous", ACT, None, [-1.0] * ACT, [1.0] * ACT),
        hidden_dims=(32,),
        policy_type=policy_type,
        options=options,
        **extra,
    )


def fit(model, batch, steps):
    """A few AdamW steps on a fixed batch; returns (first loss, last loss)."""
    optimiser = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(steps):
        loss, metrics = model.loss(batch)
        assert all(torch.isfinite(v) for v in metrics.values()) and "loss" in metrics
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
    return losses[0], losses[-1]


class TestGMM:
    def test_keeps_two_modes_apart_and_reports_their_weights(self):
        gen = torch.Generator().manual_seed(0)
        model = GMMModel(spec("gmm", {"num_modes": 2}), generator=gen)
        obs = torch.randn(1, OBS, generator=gen).expand(B, OBS)  # one state...
        sign = torch.where(torch.rand(B, generator=gen) < 0.5, -1.0, 1.0)[:, None]
        actions = sign * torch.ones(B, ACT)  # ...asking for +1 or -1
        first, last = fit(model, Batch(obs[None], actions[None], generator=gen), steps=300)
        assert last < first - 1.0
        with torch.no_grad():
            out = model.serve(obs)
        assert out["actions"].shape == (B, ACT) and out["std"].shape == (B, ACT)
        assert torch.allclose(out["mode_weights"].sum(-1), torch.ones(B))
        assert torch.all(out["actions"].abs().mean(-1) > 0.5)  # a mode, never their average 0
        assert torch.all(out["std"] > 0.5)  # the spread of the two modes at +-1

    def test_ensemble_pools_the_members_components_and_sampling_is_seeded(self):
        model = GMMModel(spec("gmm", {"num_modes": 3}, ensemble_size=4))
        obs = torch.randn(7, OBS)
        with torch.no_grad():
            assert model.serve(obs)["mode_weights"].shape == (7, 12)
            a, b = (model.serve(obs, generator=torch.Generator().manual_seed(7))["actions"] for _ in range(2))
        assert torch.equal(a, b)

    def test_validation_selects_on_the_served_actions_error(self):
        gen = torch.Generator().manual_seed(1)
        model = GMMModel(spec("gmm", {"num_modes": 3}), generator=gen)
        obs, actions = torch.randn(B, OBS, generator=gen), torch.randn(B, ACT, generator=gen)
        _, metrics = model.loss(Batch(model.normalizer.inputs(obs)[None], actions[None], training=False))
        with torch.no_grad():
            served = model.serve(obs)["actions"]
        standardised = (served - model.normalizer.to_env(actions)) / model.normalizer.action_std
        assert torch.allclose(metrics["selection"], standardised.square().mean())


class TestACT:
    @pytest.mark.parametrize("cvae", [False, True])
    def test_predicts_chunks_and_learns(self, cvae):
        gen = torch.Generator().manual_seed(0)
        options = {"chunk_size": 4, "history": 2, "d_model": 16, "cvae": cvae}
        model = ACTModel(spec("act", options), generator=gen)
        window, chunk = torch.randn(1, B, 3, OBS, generator=gen), torch.randn(1, B, 4, ACT, generator=gen)
        mask = torch.ones(1, B, 4, dtype=torch.bool)
        mask[..., -1] = False  # past the episode's end: not in the loss
        first, last = fit(model, Batch(window, chunk, mask, generator=gen), steps=60)
        assert last < first
        model.eval()
        with torch.no_grad():
            out = model.serve(torch.randn(3, OBS), None, torch.randn(3, 2, OBS))
        assert out["action_chunks"].shape == (3, 4, ACT)
        assert torch.equal(out["actions"], out["action_chunks"][:, 0])

    def test_hypotheses_keep_two_ways_of_acting_apart(self):
        """One state, chunks of +1 or -1: two hypotheses answer one mode, never their average
        0 (what one chunk learns), and their spread is the uncertainty."""
        gen = torch.Generator().manual_seed(0)
        model = ACTModel(spec("act", {"chunk_size": 3, "d_model": 16, "num_modes": 2}), generator=gen)
        obs = torch.randn(1, OBS, generator=gen).expand(B, OBS)
        sign = torch.where(torch.arange(B) % 2 == 0, -1.0, 1.0)[:, None, None]
        chunks = sign * torch.ones(B, 3, ACT)
        fit(
            model,
            Batch(
                model.normalizer.inputs(obs)[None], chunks[None], torch.ones(1, B, 3, dtype=torch.bool), gen
            ),
            steps=300,
        )
        model.eval()
        with torch.no_grad():
            out = model.serve(obs[:2])
            _, metrics = model.loss(Batch(model.normalizer.inputs(obs)[None], chunks[None], training=False))
        assert torch.all(out["action_chunks"].abs() > 0.8)  # a mode, never their average 0
        assert torch.all(out["std"] > 0.8)  # the hypotheses at -1 and +1
        assert metrics["selection"] < 0.05  # both modes are servable: neither is an error
        single = ACTModel(spec("act", {"chunk_size": 3, "d_model": 16, "num_modes": 1}), generator=gen)
        fit(
            single,
            Batch(
                single.normalizer.inputs(obs)[None], chunks[None], torch.ones(1, B, 3, dtype=torch.bool), gen
            ),
            steps=300,
        )
        with torch.no_grad():
            assert torch.all(single.serve(obs[:2])["action_chunks"].abs() < 0.2)  # one chunk averages

    def test_versions_stored_before_the_direct_head_load_without_it(self):
        from learning.serving.policy import Policy

        options = ACTConfig(chunk_size=4, d_model=16).to_dict()
        assert options["direct_head"] is True and ACTModel(spec("act", options)).direct is not None
        before = {k: v for k, v in options.items() if k != "direct_head"}  # as an earlier version stored it
        stored = spec("act", before)
        old = Policy(stored, ACTModel(stored, generator=torch.Generator().manual_seed(0)))
        assert old.model.direct is None
        loaded = Policy.from_files(*old.to_files())
        obs = torch.randn(3, OBS)
        with torch.no_grad():
            a, b = loaded.model.serve(obs), old.model.serve(obs)
        assert loaded.model.direct is None and torch.equal(a["action_chunks"], b["action_chunks"])

    def test_history_of_the_wrong_length_is_refused(self):
        model = ACTModel(spec("act", {"history": 2, "d_model": 16}))
        with pytest.raises(ValueError, match="history"):
            model.serve(torch.randn(3, OBS), None, torch.randn(3, 1, OBS))


class TestDiffusion:
    def test_learns_to_denoise_and_samples_seeded_chunks(self):
        gen = torch.Generator().manual_seed(0)
        model = DiffusionModel(spec("diffusion", {"horizon": 4}), generator=gen)
        window = torch.randn(1, B, 2, OBS, generator=gen)
        chunk = torch.rand(1, B, 4, ACT, generator=gen) * 1.6 - 0.8  # inside the box: sampling clips to it
        first, last = fit(model, Batch(window, chunk, generator=gen), steps=100)
        assert last < first
        obs, past = window[0, :3, 1], window[0, :3, :1]  # trained windows: samples inside the box
        with torch.no_grad():
            a, b = (model.serve(obs, None, past, torch.Generator().manual_seed(1)) for _ in range(2))
            c = model.serve(obs, None, past, torch.Generator().manual_seed(2))
        assert a["action_chunks"].shape == (3, 4, ACT) and a["std"].shape == (3, ACT)
        assert torch.equal(a["action_chunks"], b["action_chunks"])
        assert not torch.equal(a["action_chunks"], c["action_chunks"])
        assert torch.all(a["std"] > 0)

    def test_validation_selects_on_the_closest_of_its_samples(self):
        """Half the demonstrations go one way, half the other, from the same windows: a model
        that samples both modes is right, and one sample from the other mode is no error."""
        gen = torch.Generator().manual_seed(0)
        one = DiffusionModel(spec("diffusion", {"horizon": 2, "num_samples": 1}), generator=gen)
        window = torch.randn(1, 1, 2, OBS, generator=gen).expand(1, 64, 2, OBS)
        side = torch.where(torch.arange(64) % 2 == 0, 0.6, -0.6)  # (B,)
        chunk = side[None, :, None, None].expand(1, 64, 2, ACT).contiguous()
        fit(one, Batch(window, chunk, generator=gen), steps=400)
        eight = DiffusionModel(spec("diffusion", {"horizon": 2, "num_samples": 8}))
        eight.load_state_dict(one.state_dict())
        with torch.no_grad():
            _, single = one.loss(Batch(window, chunk, training=False))
            _, closest = eight.loss(Batch(window, chunk, training=False))
        assert closest["selection"] < 0.25 * single["selection"], (closest, single)


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: GMMConfig(num_modes=0), "num_modes"),
        (lambda: ACTConfig(chunk_size=0), "chunk_size"),
        (lambda: ACTConfig(d_model=30, num_heads=4), "num_heads"),
        (lambda: ACTConfig(chunk_size=4, execute_steps=5), "execute_steps"),
        (lambda: DiffusionConfig(sampling_steps=200, diffusion_steps=100), "sampling_steps"),
        (lambda: DiffusionConfig(history=-1), "history"),
        (lambda: GMMConfig(nll_beta=2.0), "nll_beta"),
        (lambda: ACTConfig(loss="huber"), "loss"),
    ],
)
def test_bad_options_name_the_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()


def test_presets_size_each_family_and_a_requests_options_win():
    standard = TrainConfig.from_dict({"policy_type": "act"})
    assert standard.family_options == ACTConfig()
    big = TrainConfig.from_dict({"policy_type": "act", "num_layers": 3}, preset="aggressive")
    options = big.family_options
    assert (options.d_model, options.num_layers, big.hidden_dims) == (64, 3, (512, 512, 256))
    assert TrainConfig.from_dict({"policy_type": "gmm"}, preset="conservative").family_options.num_modes == 2
    assert TrainConfig.from_dict({}, preset="aggressive").family_options == MLPConfig()  # common sizes only
