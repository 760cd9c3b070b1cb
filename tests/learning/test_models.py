"""The model registry, family configs, policy spec versions (v1 artifacts still load)."""

from pathlib import Path

import numpy as np
import pytest
import torch

from learning.models.registry import FAMILIES, POLICY_TYPES, get_family, spec_from_dict
from learning.serving.policy import Policy
from learning.spec import FORMAT_VERSION, PolicySpec
from learning.train.config import TrainConfig

FIXTURES = Path(__file__).parent / "fixtures"
V1_CASES = ["continuous_ensemble_goal", "continuous_bounded", "discrete_ensemble"]


class TestRegistry:
    def test_mlp_is_the_default_family(self):
        assert POLICY_TYPES[0] == "mlp" and TrainConfig().policy_type == "mlp"

    def test_unknown_policy_type_names_the_allowed_ones(self):
        with pytest.raises(ValueError, match=r"policy_type: must be mlp"):
            get_family("transformer-xl")
        with pytest.raises(ValueError, match=r"policy_type: must be mlp"):
            TrainConfig.from_dict({"policy_type": "nope"})

    @pytest.mark.parametrize("policy_type", POLICY_TYPES)
    def test_family_options_do_not_shadow_common_keys(self, policy_type):
        common = set(TrainConfig().to_dict())
        assert not set(FAMILIES[policy_type].config.option_names()) & (common - set())

    def test_an_option_of_no_family_is_refused_with_the_allowed_keys(self):
        with pytest.raises(ValueError, match=r"chunk_size: unknown config key \(allowed: .*hidden_dims"):
            TrainConfig.from_dict({"policy_type": "mlp", "chunk_size": 4})

    def test_config_round_trip_keeps_the_family(self):
        config = TrainConfig.from_dict({"policy_type": "mlp", "hidden_dims": [8]})
        d = config.to_dict()
        assert d["policy_type"] == "mlp" and "options" not in d
        assert TrainConfig.from_dict(d) == config


def load_v1(name: str) -> Policy:
    weights = (FIXTURES / f"policy_v1_{name}.safetensors").read_bytes()
    return Policy.from_files(weights, (FIXTURES / f"policy_v1_{name}.json").read_text())


class TestVersionOneArtifacts:
    """Fixtures written by main before format version 2 (``fixtures/make_policy_v1.py``)."""

    @pytest.mark.parametrize("name", V1_CASES)
    def test_load_as_mlp_and_predict_the_same_numbers(self, name):
        """Bit for bit through the torch forward that wrote the fixture; ``Policy.predict``
        answers these few rows through numpy (``learning.serving.small_batch``), whose
        BLAS sums in another order: the same numbers up to float32 rounding."""
        policy = load_v1(name)
        assert policy.spec.policy_type == "mlp"
        with np.load(FIXTURES / "policy_v1_expected.npz", allow_pickle=False) as expected:
            obs = expected[f"{name}.observations"]
            goals = expected[f"{name}.goals"] if f"{name}.goals" in expected else None
            torch_path = policy.model.predict(
                torch.from_numpy(obs), None if goals is None else torch.from_numpy(goals)
            )
            served = policy.predict(obs, goals)
            for field in ("actions", "std", "probabilities", "entropy", "agreement"):
                if f"{name}.{field}" in expected:
                    want = expected[f"{name}.{field}"]
                    np.testing.assert_array_equal(getattr(torch_path, field), want)
                    np.testing.assert_allclose(getattr(served, field), want, rtol=1e-5, atol=1e-6)
                else:
                    assert getattr(torch_path, field) is None and getattr(served, field) is None

    @pytest.mark.parametrize("name", V1_CASES)
    def test_saved_again_they_are_the_current_version(self, name):
        policy = load_v1(name)
        weights, config = policy.to_files()
        again = Policy.from_files(weights, config)
        assert again.spec.to_dict()["format_version"] == FORMAT_VERSION == 3
        assert again.spec == policy.spec

    def test_unknown_version_is_refused(self):
        d = PolicySpec.from_dict(
            __import__("json").loads((FIXTURES / "policy_v1_discrete_ensemble.json").read_text())
        ).to_dict()
        d["format_version"] = 4
        with pytest.raises(ValueError, match="format_version 4 is not supported"):
            PolicySpec.from_dict(d)

    def test_version_2_options_are_validated(self):
        d = load_v1("discrete_ensemble").spec.to_dict()
        d["options"] = {"num_modes": 3}
        with pytest.raises(ValueError, match="num_modes: unknown option"):
            spec_from_dict(d)
        d["options"], d["policy_type"] = {}, "nope"
        with pytest.raises(ValueError, match="policy_type"):
            spec_from_dict(d)
