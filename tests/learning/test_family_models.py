"""The gmm, act and diffusion modules on their own: shapes, learning, seeded sampling."""

import pytest
import torch

from learning.models.act import ACTConfig, ACTPolicy
from learning.models.diffusion import DiffusionConfig, DiffusionPolicy
from learning.models.gmm import GMMConfig, GMMPolicy

OBS, ACT, B = 5, 2, 16


def fit(model, loss_of, steps=30):
    """A few AdamW steps on a fixed batch; returns (first loss, last loss)."""
    optimiser = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(steps):
        loss, metrics = loss_of()
        assert all(torch.isfinite(v) for v in metrics.values())
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
    return losses[0], losses[-1]


def bimodal_batch(gen):
    obs = torch.randn(1, OBS, generator=gen).expand(B, OBS)  # one state...
    sign = torch.where(torch.rand(B, generator=gen) < 0.5, -1.0, 1.0)[:, None]
    return obs, sign * torch.ones(B, ACT)  # the same state asks for +1 or -1


class TestGMM:
    def test_learns_both_modes_and_reports_their_weights(self):
        gen = torch.Generator().manual_seed(0)
        model = GMMPolicy(observation_dim=OBS, action_dim=ACT, num_modes=2, hidden_dims=(32,), generator=gen)
        obs, actions = bimodal_batch(gen)
        first, last = fit(model, lambda: model.loss(obs[None], actions[None]), steps=300)
        assert last < first - 1.0
        with torch.no_grad():
            out = model.predict(obs)
        assert out["actions"].shape == (B, ACT) and out["std"].shape == (B, ACT)
        assert torch.allclose(out["mode_weights"].sum(-1), torch.ones(B))
        # the mode's mean is one of the two demonstrated actions, never their average 0
        assert torch.all(out["actions"].abs().mean(-1) > 0.5)
        assert torch.all(out["std"] > 0.5)  # the spread of two modes at +-1

    def test_ensemble_pools_the_members_components(self):
        model = GMMPolicy(observation_dim=OBS, action_dim=ACT, num_modes=3, ensemble_size=4)
        with torch.no_grad():
            out = model.predict(torch.randn(7, OBS))
        assert out["mode_weights"].shape == (7, 12)

    def test_sampling_is_seeded(self):
        model = GMMPolicy(observation_dim=OBS, action_dim=ACT)
        obs = torch.randn(4, OBS)
        with torch.no_grad():
            a, b = (model.predict(obs, torch.Generator().manual_seed(7))["actions"] for _ in range(2))
        assert torch.equal(a, b)


class TestACT:
    @pytest.mark.parametrize("cvae", [False, True])
    def test_predicts_chunks_and_learns(self, cvae):
        gen = torch.Generator().manual_seed(0)
        model = ACTPolicy(
            observation_dim=OBS, action_dim=ACT, chunk_size=4, history=2, d_model=16, cvae=cvae, generator=gen
        )
        window, chunk = torch.randn(B, 3, OBS, generator=gen), torch.randn(B, 4, ACT, generator=gen)
        mask = torch.ones(B, 4, dtype=torch.bool)
        mask[:, -1] = False  # past the episode's end: not in the loss
        first, last = fit(model, lambda: model.loss(window, chunk, mask), steps=60)
        assert last < first
        model.eval()
        with torch.no_grad():
            out = model.predict(torch.randn(3, OBS), torch.randn(3, 2, OBS))
        assert out["action_chunks"].shape == (3, 4, ACT)
        assert torch.equal(out["actions"], out["action_chunks"][:, 0])

    def test_history_of_the_wrong_length_is_refused(self):
        model = ACTPolicy(observation_dim=OBS, action_dim=ACT, history=2, d_model=16)
        with pytest.raises(ValueError, match="history"):
            model.predict(torch.randn(3, OBS), torch.randn(3, 1, OBS))


class TestDiffusion:
    def test_learns_the_noise_and_samples_seeded_chunks(self):
        gen = torch.Generator().manual_seed(0)
        model = DiffusionPolicy(
            observation_dim=OBS, action_dim=ACT, horizon=4, hidden_dims=(64, 64), generator=gen
        )
        window, chunk = torch.randn(B, 2, OBS, generator=gen), torch.randn(B, 4, ACT, generator=gen)
        first, last = fit(model, lambda: model.loss(window, chunk, generator=gen), steps=100)
        assert last < first
        obs, hist = torch.randn(3, OBS), torch.randn(3, 1, OBS)
        with torch.no_grad():
            a, b = (model.predict(obs, hist, torch.Generator().manual_seed(1)) for _ in range(2))
            c = model.predict(obs, hist, torch.Generator().manual_seed(2))
        assert a["action_chunks"].shape == (3, 4, ACT) and a["std"].shape == (3, ACT)
        assert torch.equal(a["action_chunks"], b["action_chunks"])
        assert not torch.equal(a["action_chunks"], c["action_chunks"])
        assert torch.all(a["std"] > 0)


class TestConfigs:
    @pytest.mark.parametrize(
        ("make", "field"),
        [
            (lambda: GMMConfig(num_modes=0), "num_modes"),
            (lambda: ACTConfig(chunk_size=0), "chunk_size"),
            (lambda: ACTConfig(d_model=30, num_heads=4), "num_heads"),
            (lambda: ACTConfig(chunk_size=4, execute_steps=5), "execute_steps"),
            (lambda: DiffusionConfig(sampling_steps=200, diffusion_steps=100), "sampling_steps"),
            (lambda: DiffusionConfig(history=-1), "history"),
        ],
    )
    def test_bad_options_name_the_field(self, make, field):
        with pytest.raises(ValueError, match=field):
            make()
