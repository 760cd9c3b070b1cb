"""Training configuration for behavioural cloning: one frozen dataclass plus the presets."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Literal

from learning.checks import bounded, check_bounds
from learning.checks import check_bool as _check_bool
from learning.checks import fail as _fail
from learning.checks import int_tuple as _int_tuple
from learning.models.base import FamilyConfig
from learning.models.registry import get_family
from learning.spec import ACTIVATIONS, DEFAULT_POLICY_TYPE, IMAGE_ENCODERS, MAX_ENSEMBLE_SIZE

Activation = Literal["relu", "tanh", "elu"]
ImageEncoder = Literal["conv", "resnet18"]
MAX_LAYER_WIDTH = 8192
MAX_LAYERS = 16
CAMERA_MAX_STEPS = 2000
"""Default ``camera_max_steps``: ReacherPixels' 100 expert episodes train their 100 epochs (1,700
steps of 256), InvertedPendulumPixels' 10 train 2000 of their 3,500. act with history 1 there,
training seed 1: a mean return of 928 of 1000 after 1000 steps (the cart ran into the end of
the rail), 1000 on 8 of 8 episodes after 2000; seeds 0 and 2: 1.000 normalised after 1000 steps and after
2000 (20 episodes, 13 min each at load 3-4), seed 3: 1.000 after 1000."""


@dataclass(frozen=True)
class Augmentation:
    """Static data augmentation: noisy copies of the training transitions."""

    copies: int = bounded(0, 0, 100)
    """Extra copies of every training transition (0 turns augmentation off)."""
    noise_std: float = bounded(0.0, 0.0)
    """Std of the Gaussian noise added to the copies' normalised observations."""

    def __post_init__(self) -> None:
        check_bounds(self, prefix="augmentation.")

    def to_dict(self) -> dict[str, Any]:
        return {"copies": self.copies, "noise_std": self.noise_std}

    @classmethod
    def from_dict(cls, d: Any, base: Augmentation | None = None) -> Augmentation:
        if isinstance(d, Augmentation):
            return d
        if not isinstance(d, dict):
            _fail("augmentation", "an object {copies, noise_std}", d)
        unknown = sorted(set(d) - {"copies", "noise_std"})
        if unknown:
            raise ValueError(f"augmentation.{unknown[0]}: unknown key (allowed: copies, noise_std)")
        return replace(base or cls(), **d)


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides how a BC policy is trained. Defaults are the `standard` preset."""

    hidden_dims: tuple[int, ...] = field(
        default=(256, 256), metadata={"max_items": MAX_LAYERS, "item_ge": 1, "item_le": MAX_LAYER_WIDTH}
    )
    """Widths of the hidden layers of every ensemble member; () gives a linear policy."""
    activation: Activation = "relu"
    """Hidden-layer non-linearity: relu, tanh or elu."""
    lr: float = bounded(1e-3, gt=0.0, le=1.0)
    """AdamW learning rate."""
    batch_size: int = bounded(256, 1, 1 << 20)
    """Transitions per gradient step (per ensemble member); capped at the training-set size."""
    epochs: int = bounded(100, 1, 100_000)
    """Passes over the training split (ignored when max_steps is set). ``from_dict`` gives a
    family with a length of its own (``FamilyConfig.TRAINING``: gmm 200, diffusion 300) its
    epochs unless the request sends epochs or max_steps."""
    max_steps: int | None = bounded(None, 1, 100_000_000)
    """Cap on gradient steps; when set it replaces epochs (the last epoch may be partial)."""
    val_split: float = bounded(0.1, 0.0, lt=1.0)
    """Fraction of episodes held out for validation (0 keeps the last weights, no validation)."""
    dropout: float = bounded(0.0, 0.0, lt=1.0)
    """Dropout probability after every hidden activation, during training only."""
    weight_decay: float = bounded(0.0, 0.0)
    """Decoupled (AdamW) weight decay, applied to all weights and biases."""
    ensemble_size: int = bounded(1, 1, MAX_ENSEMBLE_SIZE)
    """Number of members; >1 trains each on its own bootstrap resample and reports uncertainty."""
    augmentation: Augmentation = field(default_factory=Augmentation)
    """Noisy copies of the training transitions, made once before training."""
    noise_injection_std: float = bounded(0.0, 0.0)
    """Std of Gaussian noise added to the normalised observations at every step."""
    action_reg_coef: float = bounded(0.0, 0.0)
    """Weight of an L2 penalty on predicted (standardised) actions or on logits."""
    normalize_observations: bool = True
    """Standardise inputs (and continuous targets; the served policy un-standardises)."""
    bound_actions: bool = False
    """Squash continuous actions into the action box [low, high] with tanh."""
    observation_mask: tuple[int, ...] = field(default=(), metadata={"item_ge": 0, "unique": True})
    """Observation indices dropped from the input (against causal confusion)."""
    keep_best: bool = True
    """Keep the weights of the epoch with the best validation loss (or the family's selection
    metric); false keeps the last epoch's, validation is still reported (the default of gmm
    and diffusion, ``FamilyConfig.TRAINING``)."""
    ema_decay: float | None = bounded(None, 0.0, lt=1.0)
    """Keep an exponential moving average of the weights (this decay per step) and store it
    instead of the raw weights (validation still scores the raw ones); null: off (the
    default but for act, 0.99: ``FamilyConfig.TRAINING``)."""
    early_stopping_patience: int | None = bounded(None, 1)
    """Stop after this many epochs without a better validation loss; None trains all epochs."""
    seed: int = bounded(0, 0, 2**63 - 1)
    """Seed of every random choice: split, initialisation, batches, bootstrap, noise, dropout."""
    image_encoder: ImageEncoder = "conv"
    """Per-camera image encoder for datasets with cameras: conv (small conv net + spatial
    softmax) or resnet18 (ResNet-18's trunk, trained from scratch); ignored without cameras."""
    random_shift: int = bounded(4, 0, 32)
    """Camera frames are shifted by up to this many pixels each way per training sample
    (DrQ's random shift, border replicated); 0 turns it off; ignored without cameras."""
    camera_max_steps: int | None = field(default=CAMERA_MAX_STEPS, metadata={"ge": 1})
    """Cap on gradient steps for a dataset with cameras, where frames train at about 2,000 a
    second on one CPU thread (a few hundred before the chunked encoder: 100 epochs of 5,000
    64x64 frames took 36 min); ``from_dict`` drops it (null) when the request sets epochs or
    max_steps; ignored without cameras."""
    policy_type: str = DEFAULT_POLICY_TYPE
    """The policy family (``learning.models.registry``): mlp, ..."""
    options: Any = None
    """The family's own options: a ``FamilyConfig`` of ``policy_type`` (a dict is parsed; None
    gives its defaults). In ``from_dict``/``to_dict`` they sit next to the common keys."""

    def __post_init__(self) -> None:
        family = get_family(self.policy_type)
        object.__setattr__(self, "options", family.config.from_dict(self.options or {}))
        # Accept lists and dicts (JSON) for the composite fields, store them frozen.
        dims = _int_tuple("hidden_dims", self.hidden_dims)
        object.__setattr__(self, "hidden_dims", dims)
        object.__setattr__(self, "observation_mask", _int_tuple("observation_mask", self.observation_mask))
        object.__setattr__(self, "augmentation", Augmentation.from_dict(self.augmentation))
        self._validate()

    def _validate(self) -> None:
        if len(self.hidden_dims) > MAX_LAYERS or any(not 1 <= d <= MAX_LAYER_WIDTH for d in self.hidden_dims):
            _fail(
                "hidden_dims",
                f"at most {MAX_LAYERS} widths in [1, {MAX_LAYER_WIDTH}]",
                list(self.hidden_dims),
            )
        if self.activation not in ACTIVATIONS:
            _fail("activation", " | ".join(ACTIVATIONS), self.activation)
        check_bounds(self)  # the bounded fields: lr, batch_size, epochs, ...
        _check_bool("normalize_observations", self.normalize_observations)
        _check_bool("bound_actions", self.bound_actions)
        _check_bool("keep_best", self.keep_best)
        mask = self.observation_mask
        if any(i < 0 for i in mask) or len(set(mask)) != len(mask):
            _fail("observation_mask", "distinct non-negative observation indices", list(mask))
        if self.early_stopping_patience is not None:
            if self.val_split == 0:
                _fail(
                    "early_stopping_patience",
                    "null when val_split is 0 (nothing to watch)",
                    self.early_stopping_patience,
                )
        cap = self.camera_max_steps
        if cap is not None and (not isinstance(cap, int) or isinstance(cap, bool) or cap < 1):
            _fail("camera_max_steps", "an integer >= 1 or null", cap)
        if self.image_encoder not in IMAGE_ENCODERS:
            _fail("image_encoder", " | ".join(IMAGE_ENCODERS), self.image_encoder)
        get_family(self.policy_type).check_common(
            self.policy_type,
            ensemble_size=self.ensemble_size,
            bound_actions=self.bound_actions,
            action_reg_coef=self.action_reg_coef,
        )

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None = None, preset: str | None = None) -> TrainConfig:
        """Start from `preset` (default `standard`: common sizes, and the family's own from its
        config's ``PRESETS``) and apply the overrides in `d`."""
        if preset is None:
            preset = "standard"
        if preset not in PRESETS:
            _fail("preset", " | ".join(PRESETS), preset)
        base = PRESETS[preset]
        d = dict(d or {})
        family = get_family(d.get("policy_type", base.policy_type))
        common = {f.name for f in fields(cls)} - {"options"}
        names = common | set(family.config.option_names())
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"{unknown[0]}: unknown config key (allowed: {', '.join(sorted(names))})")
        options = family.config.PRESETS.get(preset, {}) | {k: d.pop(k) for k in set(d) - common}
        if {"epochs", "max_steps"} & set(d) and "camera_max_steps" not in d:
            d["camera_max_steps"] = None  # the request chose a length (a family's own is capped)
        d = _training_defaults(family.config.TRAINING, d)
        if "augmentation" in d:
            d["augmentation"] = Augmentation.from_dict(d["augmentation"], base.augmentation)
        return replace(base, **d, options=family.config.from_dict(options))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (tuples become lists); the family's options next to the common keys."""
        d = asdict(self)
        del d["options"]
        d["hidden_dims"] = list(self.hidden_dims)
        d["observation_mask"] = list(self.observation_mask)
        d["augmentation"] = self.augmentation.to_dict()
        return d | self.family_options.to_dict()

    def total_steps(self, steps_per_epoch: int, cameras: bool) -> int:
        """Gradient steps to train: ``max_steps``, else ``epochs`` of ``steps_per_epoch``, at
        most ``camera_max_steps`` on a dataset with ``cameras``."""
        if self.max_steps is not None:
            return self.max_steps
        steps = self.epochs * steps_per_epoch
        if cameras and self.camera_max_steps is not None:
            return min(steps, self.camera_max_steps)
        return steps

    @property
    def family_options(self) -> FamilyConfig:
        """``options``, typed (``__post_init__`` made it the family's config)."""
        assert isinstance(self.options, FamilyConfig)
        return self.options


def _training_defaults(training: dict[str, Any], d: dict[str, Any]) -> dict[str, Any]:
    """The request's common keys ``d`` completed with the family's ``TRAINING`` defaults: its
    length (epochs or max_steps) unless the request chose one, its val_split unless the
    request asks something of validation (keep_best, a patience: then it keeps the best
    epoch), any other key unless the request sent it."""
    length = ("epochs", "max_steps")
    skip = set(d)
    if skip & set(length):
        skip |= set(length)
    if d.get("early_stopping_patience") is not None:  # stopping on validation keeps the best
        skip |= {"val_split", "keep_best"}
    if "keep_best" in d:
        skip.add("val_split")
    return {k: v for k, v in training.items() if k not in skip} | d


PRESETS: dict[str, TrainConfig] = {
    "conservative": TrainConfig(hidden_dims=(128, 128), lr=1e-4, batch_size=128),
    "standard": TrainConfig(hidden_dims=(256, 256), lr=1e-3, batch_size=256),
    "aggressive": TrainConfig(hidden_dims=(512, 512, 256), lr=3e-3, batch_size=512),
}
