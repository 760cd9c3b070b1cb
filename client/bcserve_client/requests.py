"""Request types of the bcserve API: ``config`` of a training job per policy family, ``options``
per algorithm, the training and evaluation bodies (``TypedDict``s: plain dicts, checked by type
checkers), and the names they use.

Generated from the server's /openapi.json by ``python -m app.schemas.client_types``; do not edit
(``tests/client/test_request_types.py`` fails when this file and the server's document differ).
"""

from __future__ import annotations

from typing import Literal, Required, TypedDict


class RewardRef(TypedDict, total=False):
    """A stored learned reward: the policy version that carries it."""
    policy: Required[str]
    """Policy name."""
    version: int | str | None
    """A version number or an alias; default production, else latest."""


class Augmentation(TypedDict, total=False):
    """Static data augmentation: noisy copies of the training transitions."""
    copies: int
    """Extra copies of every training transition (0 turns augmentation off). Range [0, 100]. Default
    0."""
    noise_std: float
    """Std of the Gaussian noise added to the copies' normalised observations. Range [0.0, inf).
    Default 0.0."""


class MlpTrainConfig(TypedDict, total=False):
    """policy_type mlp. The ``mlp`` family has no options of its own: its sizes are the common
    ``hidden_dims``, ``activation`` and ``ensemble_size``; its loss options the common
    ``dropout`` and ``action_reg_coef``. Defaults: the standard preset."""
    hidden_dims: list[int]
    """Widths of the hidden layers of every ensemble member; () gives a linear policy. Presets:
    conservative [128, 128], aggressive [512, 512, 256]. At most 16 items; items in [1, 8192].
    Default [256, 256]."""
    activation: Literal["relu", "tanh", "elu"]
    """Hidden-layer non-linearity: relu, tanh or elu. Default "relu"."""
    lr: float
    """AdamW learning rate. Presets: conservative 0.0001, aggressive 0.003. Range (0.0, 1.0].
    Default 0.001."""
    batch_size: int
    """Transitions per gradient step (per ensemble member); capped at the training-set size.
    Presets: conservative 128, aggressive 512. Range [1, 1048576]. Default 256."""
    epochs: int
    """Passes over the training split (ignored when max_steps is set). ``from_dict`` gives a family
    with a length of its own (``FamilyConfig.TRAINING``: gmm 200, diffusion 300) its epochs
    unless the request sends epochs or max_steps. Range [1, 100000]. Default 100."""
    max_steps: int | None
    """Cap on gradient steps; when set it replaces epochs (the last epoch may be partial). Range [1,
    100000000]."""
    val_split: float
    """Fraction of episodes held out for validation (0 keeps the last weights, no validation). Range
    [0.0, 1.0). Default 0.1."""
    dropout: float
    """Dropout probability after every hidden activation, during training only. Range [0.0, 1.0).
    Default 0.0."""
    weight_decay: float
    """Decoupled (AdamW) weight decay, applied to all weights and biases. Range [0.0, inf). Default
    0.0."""
    ensemble_size: int
    """Number of members; >1 trains each on its own bootstrap resample and reports uncertainty.
    Range [1, 64]. Default 1."""
    augmentation: Augmentation
    """Noisy copies of the training transitions, made once before training. Default {"copies": 0,
    "noise_std": 0.0}."""
    noise_injection_std: float
    """Std of Gaussian noise added to the normalised observations at every step. Range [0.0, inf).
    Default 0.0."""
    action_reg_coef: float
    """Weight of an L2 penalty on predicted (standardised) actions or on logits. Range [0.0, inf).
    Default 0.0."""
    normalize_observations: bool
    """Standardise inputs (and continuous targets; the served policy un-standardises). Default true."""
    bound_actions: bool
    """Squash continuous actions into the action box [low, high] with tanh. Default false."""
    observation_mask: list[int]
    """Observation indices dropped from the input (against causal confusion). Items in [0, inf];
    distinct. Default []."""
    keep_best: bool
    """Keep the weights of the epoch with the best validation loss (or the family's selection
    metric); false keeps the last epoch's, validation is still reported (the default of gmm and
    diffusion, ``FamilyConfig.TRAINING``). Default true."""
    ema_decay: float | None
    """Keep an exponential moving average of the weights (this decay per step) and store it instead
    of the raw weights (validation still scores the raw ones); null: off (the default but for
    act, 0.99: ``FamilyConfig.TRAINING``). Range [0.0, 1.0)."""
    early_stopping_patience: int | None
    """Stop after this many epochs without a better validation loss; None trains all epochs. Range
    [1, inf)."""
    seed: int
    """Seed of every random choice: split, initialisation, batches, bootstrap, noise, dropout. Range
    [0, 9223372036854775808]. Default 0."""
    image_encoder: Literal["conv", "resnet18"]
    """Per-camera image encoder for datasets with cameras: conv (small conv net + spatial softmax)
    or resnet18 (ResNet-18's trunk, trained from scratch); ignored without cameras. Default
    "conv"."""
    random_shift: int
    """Camera frames are shifted by up to this many pixels each way per training sample (DrQ's
    random shift, border replicated); 0 turns it off; ignored without cameras. Range [0, 32].
    Default 4."""
    camera_max_steps: int | None
    """Cap on gradient steps for a dataset with cameras, where frames train at about 2,000 a second
    on one CPU thread (a few hundred before the chunked encoder: 100 epochs of 5,000 64x64 frames
    took 36 min); ``from_dict`` drops it (null) when the request sets epochs or max_steps;
    ignored without cameras. Range [1, inf). Default 2000."""
    policy_type: Literal["mlp"]
    """The policy family: mlp for these options (others: gmm, act, diffusion). The default. Default
    "mlp"."""


class GmmTrainConfig(TypedDict, total=False):
    """policy_type gmm. Options of ``gmm``; the trunk takes the common hidden_dims, activation,
    dropout, ensemble_size. Trains 200 epochs on every episode (``TRAINING``) and keeps its mode
    through a rollout: for two ways of acting in one state (bimodal Reacher success 0.93,
    Pendulum-v1 0.997 normalised, mean of 3 training seeds, ``benchmarks/families_quality.py``);
    not for pauses (0.23). Defaults: the standard preset, with the family's own {'epochs': 200,
    'val_split': 0.0}."""
    hidden_dims: list[int]
    """Widths of the hidden layers of every ensemble member; () gives a linear policy. Presets:
    conservative [128, 128], aggressive [512, 512, 256]. At most 16 items; items in [1, 8192].
    Default [256, 256]."""
    activation: Literal["relu", "tanh", "elu"]
    """Hidden-layer non-linearity: relu, tanh or elu. Default "relu"."""
    lr: float
    """AdamW learning rate. Presets: conservative 0.0001, aggressive 0.003. Range (0.0, 1.0].
    Default 0.001."""
    batch_size: int
    """Transitions per gradient step (per ensemble member); capped at the training-set size.
    Presets: conservative 128, aggressive 512. Range [1, 1048576]. Default 256."""
    epochs: int
    """Passes over the training split (ignored when max_steps is set). ``from_dict`` gives a family
    with a length of its own (``FamilyConfig.TRAINING``: gmm 200, diffusion 300) its epochs
    unless the request sends epochs or max_steps. gmm default 200 (unless the request sets epochs
    or max_steps). Range [1, 100000]. Default 200."""
    max_steps: int | None
    """Cap on gradient steps; when set it replaces epochs (the last epoch may be partial). Range [1,
    100000000]."""
    val_split: float
    """Fraction of episodes held out for validation (0 keeps the last weights, no validation). gmm
    default 0.0 (unless the request sets epochs or max_steps). Range [0.0, 1.0). Default 0.0."""
    dropout: float
    """Dropout probability after every hidden activation, during training only. Range [0.0, 1.0).
    Default 0.0."""
    weight_decay: float
    """Decoupled (AdamW) weight decay, applied to all weights and biases. Range [0.0, inf). Default
    0.0."""
    ensemble_size: int
    """Number of members; >1 trains each on its own bootstrap resample and reports uncertainty.
    Range [1, 64]. Default 1."""
    augmentation: Augmentation
    """Noisy copies of the training transitions, made once before training. Default {"copies": 0,
    "noise_std": 0.0}."""
    noise_injection_std: float
    """Std of Gaussian noise added to the normalised observations at every step. Range [0.0, inf).
    Default 0.0."""
    action_reg_coef: float
    """Weight of an L2 penalty on predicted (standardised) actions or on logits. mlp only. Range
    [0.0, 0.0]. Default 0.0."""
    normalize_observations: bool
    """Standardise inputs (and continuous targets; the served policy un-standardises). Default true."""
    bound_actions: Literal[False]
    """Squash continuous actions into the action box [low, high] with tanh. mlp only. Default false."""
    observation_mask: list[int]
    """Observation indices dropped from the input (against causal confusion). Items in [0, inf];
    distinct. Default []."""
    keep_best: bool
    """Keep the weights of the epoch with the best validation loss (or the family's selection
    metric); false keeps the last epoch's, validation is still reported (the default of gmm and
    diffusion, ``FamilyConfig.TRAINING``). Default true."""
    ema_decay: float | None
    """Keep an exponential moving average of the weights (this decay per step) and store it instead
    of the raw weights (validation still scores the raw ones); null: off (the default but for
    act, 0.99: ``FamilyConfig.TRAINING``). Range [0.0, 1.0)."""
    early_stopping_patience: int | None
    """Stop after this many epochs without a better validation loss; None trains all epochs. Range
    [1, inf)."""
    seed: int
    """Seed of every random choice: split, initialisation, batches, bootstrap, noise, dropout. Range
    [0, 9223372036854775808]. Default 0."""
    image_encoder: Literal["conv", "resnet18"]
    """Per-camera image encoder for datasets with cameras: conv (small conv net + spatial softmax)
    or resnet18 (ResNet-18's trunk, trained from scratch); ignored without cameras. Default
    "conv"."""
    random_shift: int
    """Camera frames are shifted by up to this many pixels each way per training sample (DrQ's
    random shift, border replicated); 0 turns it off; ignored without cameras. Range [0, 32].
    Default 4."""
    camera_max_steps: int | None
    """Cap on gradient steps for a dataset with cameras, where frames train at about 2,000 a second
    on one CPU thread (a few hundred before the chunked encoder: 100 epochs of 5,000 64x64 frames
    took 36 min); ``from_dict`` drops it (null) when the request sets epochs or max_steps;
    ignored without cameras. Range [1, inf). Default 2000."""
    policy_type: Required[Literal["gmm"]]
    """The policy family: gmm for these options (others: mlp, act, diffusion)."""
    num_modes: int
    """Mixture components K per ensemble member. 3 rather than 5: on Pendulum-v1's swing-up (2000
    steps, 20 episodes, training seeds 0/1/2) 5 modes scored 0.919/0.993/0.997 normalised, 3
    scored 0.996/0.997/0.991 (``benchmarks/families_quality.py``). Presets: conservative 2,
    aggressive 8. Range [1, 32]. Default 3."""
    nll_beta: float
    """beta-NLL (Seitzer et al. 2022) per component: a component's log-likelihood term is weighted
    by its (detached) variance ** beta, so narrow components (actions that barely vary) do not
    drown the mean gradients of broad ones and hard samples are fitted rather than explained away
    by a wide component; 0 is the plain NLL. Range [0.0, 1.0]. Default 1.0."""


class ActTrainConfig(TypedDict, total=False):
    """policy_type act. Options of ``act``; the observation encoder takes the common hidden_dims and
    activation. The default sizes train the standard 100 epochs in 5-22 s on the benchmark sets
    (2 shared CPU cores) and predict in a few milliseconds; presets change the common options
    only. For pauses and several ways of acting, with the execution training chooses from the
    data (see execute_steps): pausing Reacher success 0.92, bimodal 0.93 (0.80 / 0.78 re-planning
    every step); InvertedPendulum-v5 1.00 normalised, Pendulum-v1 0.82-1.00 by training seed
    (both re-plan every step); mean of 3 training seeds, ``benchmarks/families_quality.py``.
    Defaults: the standard preset, with the family's own {'keep_best': False, 'ema_decay': 0.99}."""
    hidden_dims: list[int]
    """Widths of the hidden layers of every ensemble member; () gives a linear policy. Presets:
    conservative [128, 128], aggressive [512, 512, 256]. At most 16 items; items in [1, 8192].
    Default [256, 256]."""
    activation: Literal["relu", "tanh", "elu"]
    """Hidden-layer non-linearity: relu, tanh or elu. Default "relu"."""
    lr: float
    """AdamW learning rate. Presets: conservative 0.0001, aggressive 0.003. Range (0.0, 1.0].
    Default 0.001."""
    batch_size: int
    """Transitions per gradient step (per ensemble member); capped at the training-set size.
    Presets: conservative 128, aggressive 512. Range [1, 1048576]. Default 256."""
    epochs: int
    """Passes over the training split (ignored when max_steps is set). ``from_dict`` gives a family
    with a length of its own (``FamilyConfig.TRAINING``: gmm 200, diffusion 300) its epochs
    unless the request sends epochs or max_steps. Range [1, 100000]. Default 100."""
    max_steps: int | None
    """Cap on gradient steps; when set it replaces epochs (the last epoch may be partial). Range [1,
    100000000]."""
    val_split: float
    """Fraction of episodes held out for validation (0 keeps the last weights, no validation). Range
    [0.0, 1.0). Default 0.1."""
    dropout: float
    """Dropout probability after every hidden activation, during training only. Range [0.0, 1.0).
    Default 0.0."""
    weight_decay: float
    """Decoupled (AdamW) weight decay, applied to all weights and biases. Range [0.0, inf). Default
    0.0."""
    ensemble_size: int
    """Number of members; >1 trains each on its own bootstrap resample and reports uncertainty. act
    trains one member. Range [1, 1]. Default 1."""
    augmentation: Augmentation
    """Noisy copies of the training transitions, made once before training. Default {"copies": 0,
    "noise_std": 0.0}."""
    noise_injection_std: float
    """Std of Gaussian noise added to the normalised observations at every step. Range [0.0, inf).
    Default 0.0."""
    action_reg_coef: float
    """Weight of an L2 penalty on predicted (standardised) actions or on logits. mlp only. Range
    [0.0, 0.0]. Default 0.0."""
    normalize_observations: bool
    """Standardise inputs (and continuous targets; the served policy un-standardises). Default true."""
    bound_actions: Literal[False]
    """Squash continuous actions into the action box [low, high] with tanh. mlp only. Default false."""
    observation_mask: list[int]
    """Observation indices dropped from the input (against causal confusion). Items in [0, inf];
    distinct. Default []."""
    keep_best: bool
    """Keep the weights of the epoch with the best validation loss (or the family's selection
    metric); false keeps the last epoch's, validation is still reported (the default of gmm and
    diffusion, ``FamilyConfig.TRAINING``). act default False (unless the request sets epochs or
    max_steps). Default false."""
    ema_decay: float | None
    """Keep an exponential moving average of the weights (this decay per step) and store it instead
    of the raw weights (validation still scores the raw ones); null: off (the default but for
    act, 0.99: ``FamilyConfig.TRAINING``). act default 0.99 (unless the request sets epochs or
    max_steps). Range [0.0, 1.0). Default 0.99."""
    early_stopping_patience: int | None
    """Stop after this many epochs without a better validation loss; None trains all epochs. Range
    [1, inf)."""
    seed: int
    """Seed of every random choice: split, initialisation, batches, bootstrap, noise, dropout. Range
    [0, 9223372036854775808]. Default 0."""
    image_encoder: Literal["conv", "resnet18"]
    """Per-camera image encoder for datasets with cameras: conv (small conv net + spatial softmax)
    or resnet18 (ResNet-18's trunk, trained from scratch); ignored without cameras. Default
    "conv"."""
    random_shift: int
    """Camera frames are shifted by up to this many pixels each way per training sample (DrQ's
    random shift, border replicated); 0 turns it off; ignored without cameras. Range [0, 32].
    Default 4."""
    camera_max_steps: int | None
    """Cap on gradient steps for a dataset with cameras, where frames train at about 2,000 a second
    on one CPU thread (a few hundred before the chunked encoder: 100 epochs of 5,000 64x64 frames
    took 36 min); ``from_dict`` drops it (null) when the request sets epochs or max_steps;
    ignored without cameras. Range [1, inf). Default 2000."""
    policy_type: Required[Literal["act"]]
    """The policy family: act for these options (others: mlp, gmm, diffusion)."""
    chunk_size: int
    """Future actions predicted per observation. Range [1, 100]. Default 10."""
    history: int
    """Past observations the transformer sees next to the current one. Range [0, 32]. Default 0."""
    d_model: int
    """Token width. Presets: conservative 16, aggressive 64. Range [8, 1024]. Default 32."""
    num_layers: int
    """Transformer encoder layers. Presets: aggressive 2. Range [1, 12]. Default 1."""
    num_heads: int
    """Attention heads (must divide d_model). Presets: aggressive 4. Range [1, 64]. Default 2."""
    feedforward_dim: int
    """Hidden width of each layer's feed-forward block. Presets: conservative 32, aggressive 128.
    Range [8, 8192]. Default 64."""
    cvae: bool
    """Condition on a CVAE latent (ACT's style variable, 0 at predict time). Default false."""
    latent_dim: int
    """Size of the CVAE latent. Range [1, 256]. Default 16."""
    kl_weight: float
    """Weight of the KL term with cvae. Range [0.0, inf). Default 10.0."""
    loss: Literal["mse", "l1"]
    """Chunk loss on standardised actions: mse | l1 (ACT's). L1 fits the conditional median with
    sign-only gradients: on scripted experts (saturated, bang-bang torques, most actions near 0)
    it underfits the rare large actions and Pendulum-v1 never swings up (again with direct_head:
    -0.12 normalised, success 0.0, 20 episodes, 1500 steps; mse 0.96). Default "mse"."""
    direct_head: bool
    """Add a linear read-out of the current observation's encoder features to the chunk (a skip past
    the transformer; versions stored before this option have none). Without it the executed first
    action passes the attention and the final LayerNorm only, and on InvertedPendulum-v5's narrow
    LQR feedback training seeds 1 / 2 scored 0.40 / 0.72 normalised (1500 steps, 20 episodes),
    Pendulum-v1 0.79; with it 1.00 / 1.00 and 0.96. (Weighting the loss towards the first chunk
    steps instead: 0.74 and 0.77.) Default true."""
    num_modes: int
    """Chunk hypotheses: the head predicts num_modes chunks and their probabilities, trained winner-
    takes-all (the closest chunk learns it, the probabilities learn which was closest) and served
    as the most likely one, so demonstrations that act two ways in one state keep two chunks
    instead of their average; 1 is ACT's single chunk (versions stored before this option).
    Training seed 0, 10 episodes: bimodal Reacher success 0.5 / 0.7 re-planning every step /
    every 2 (one chunk: 0.4 / 0.5), Pendulum-v1 1.006 normalised (one chunk: 0.959). Range [1,
    8]. Default 2."""
    execute_steps: int | None
    """Default receding horizon of evaluations: actions of a chunk executed before re-planning. null
    (the default, with temporal_ensemble null): chosen from the data at the end of training and
    stored in the version's spec (``learning.train.execution``): ACT's temporal ensembling 0.01
    where the served first action's validation error is at least 0.3 of the demonstrated actions'
    variance (demonstrations that act several ways or pause: bimodal / pausing Reacher 0.39-0.80
    over training seeds 0-2), else 1, re-planning every step (precise state feedback: Pendulum-v1
    0.10-0.21, InvertedPendulum-v5 0.0001-0.08, Reacher-v5 0.04-0.09). Temporal ensembling 0.01
    on every set: bimodal / pausing Reacher success 0.93 / 0.92 against 0.78 / 0.80 re-planning
    every step, but Pendulum-v1 0.57 and InvertedPendulum-v5 0.08 normalised against 0.94 / 1.00
    (mean of 3 training seeds). Camera datasets re-plan every step (not measured there). A number
    sets it (and no choice is made). Range [1, inf)."""
    temporal_ensemble: float | None
    """Default ACT temporal-ensembling weight of evaluations; null uses execute_steps. ACT's 0.01
    averages chunks predicted up to chunk_size steps ago: it helps where demonstrations pause or
    act several ways but lags behind a fast feedback task; with execute_steps null too, training
    chooses (see execute_steps). A number sets it (and no choice is made). Range [0.0, 10.0]."""


class DiffusionTrainConfig(TypedDict, total=False):
    """policy_type diffusion. Options of ``diffusion``; the denoiser MLP takes the common
    hidden_dims. Trains 300 epochs and keeps the last weights (``TRAINING``): for pauses and
    several ways of acting (pausing Reacher success 0.83, bimodal 0.78, 0.88 executing 4 per
    chunk; Pendulum-v1 0.999, InvertedPendulum-v5 0.946 normalised; mean of 3 training seeds);
    the slowest to train and predict (DDIM, 10 steps, 4 samples). Defaults: the standard preset,
    with the family's own {'epochs': 300, 'keep_best': False}."""
    hidden_dims: list[int]
    """Widths of the hidden layers of every ensemble member; () gives a linear policy. Presets:
    conservative [128, 128], aggressive [512, 512, 256]. At most 16 items; items in [1, 8192].
    Default [256, 256]."""
    activation: Literal["relu", "tanh", "elu"]
    """Hidden-layer non-linearity: relu, tanh or elu. Default "relu"."""
    lr: float
    """AdamW learning rate. Presets: conservative 0.0001, aggressive 0.003. Range (0.0, 1.0].
    Default 0.001."""
    batch_size: int
    """Transitions per gradient step (per ensemble member); capped at the training-set size.
    Presets: conservative 128, aggressive 512. Range [1, 1048576]. Default 256."""
    epochs: int
    """Passes over the training split (ignored when max_steps is set). ``from_dict`` gives a family
    with a length of its own (``FamilyConfig.TRAINING``: gmm 200, diffusion 300) its epochs
    unless the request sends epochs or max_steps. diffusion default 300 (unless the request sets
    epochs or max_steps). Range [1, 100000]. Default 300."""
    max_steps: int | None
    """Cap on gradient steps; when set it replaces epochs (the last epoch may be partial). Range [1,
    100000000]."""
    val_split: float
    """Fraction of episodes held out for validation (0 keeps the last weights, no validation). Range
    [0.0, 1.0). Default 0.1."""
    dropout: float
    """Dropout probability after every hidden activation, during training only. Range [0.0, 1.0).
    Default 0.0."""
    weight_decay: float
    """Decoupled (AdamW) weight decay, applied to all weights and biases. Range [0.0, inf). Default
    0.0."""
    ensemble_size: int
    """Number of members; >1 trains each on its own bootstrap resample and reports uncertainty.
    diffusion trains one member. Range [1, 1]. Default 1."""
    augmentation: Augmentation
    """Noisy copies of the training transitions, made once before training. Default {"copies": 0,
    "noise_std": 0.0}."""
    noise_injection_std: float
    """Std of Gaussian noise added to the normalised observations at every step. Range [0.0, inf).
    Default 0.0."""
    action_reg_coef: float
    """Weight of an L2 penalty on predicted (standardised) actions or on logits. mlp only. Range
    [0.0, 0.0]. Default 0.0."""
    normalize_observations: bool
    """Standardise inputs (and continuous targets; the served policy un-standardises). Default true."""
    bound_actions: Literal[False]
    """Squash continuous actions into the action box [low, high] with tanh. mlp only. Default false."""
    observation_mask: list[int]
    """Observation indices dropped from the input (against causal confusion). Items in [0, inf];
    distinct. Default []."""
    keep_best: bool
    """Keep the weights of the epoch with the best validation loss (or the family's selection
    metric); false keeps the last epoch's, validation is still reported (the default of gmm and
    diffusion, ``FamilyConfig.TRAINING``). diffusion default False (unless the request sets
    epochs or max_steps). Default false."""
    ema_decay: float | None
    """Keep an exponential moving average of the weights (this decay per step) and store it instead
    of the raw weights (validation still scores the raw ones); null: off (the default but for
    act, 0.99: ``FamilyConfig.TRAINING``). Range [0.0, 1.0)."""
    early_stopping_patience: int | None
    """Stop after this many epochs without a better validation loss; None trains all epochs. Range
    [1, inf)."""
    seed: int
    """Seed of every random choice: split, initialisation, batches, bootstrap, noise, dropout. Range
    [0, 9223372036854775808]. Default 0."""
    image_encoder: Literal["conv", "resnet18"]
    """Per-camera image encoder for datasets with cameras: conv (small conv net + spatial softmax)
    or resnet18 (ResNet-18's trunk, trained from scratch); ignored without cameras. Default
    "conv"."""
    random_shift: int
    """Camera frames are shifted by up to this many pixels each way per training sample (DrQ's
    random shift, border replicated); 0 turns it off; ignored without cameras. Range [0, 32].
    Default 4."""
    camera_max_steps: int | None
    """Cap on gradient steps for a dataset with cameras, where frames train at about 2,000 a second
    on one CPU thread (a few hundred before the chunked encoder: 100 epochs of 5,000 64x64 frames
    took 36 min); ``from_dict`` drops it (null) when the request sets epochs or max_steps;
    ignored without cameras. Range [1, inf). Default 2000."""
    policy_type: Required[Literal["diffusion"]]
    """The policy family: diffusion for these options (others: mlp, gmm, act)."""
    horizon: int
    """Actions per denoised chunk. Presets: aggressive 16. Range [1, 64]. Default 8."""
    history: int
    """Past observations the denoiser is conditioned on, next to the current one. Range [0, 32].
    Default 1."""
    diffusion_steps: int
    """DDPM noise levels in training. Range [2, 1000]. Default 100."""
    sampling_steps: int
    """DDIM steps at predict time (at most diffusion_steps). Presets: conservative 5, aggressive 16.
    Range [1, 1000]. Default 10."""
    num_samples: int
    """Chunks drawn per observation at predict time; their spread is the uncertainty. Presets:
    conservative 2, aggressive 8. Range [1, 64]. Default 4."""
    execute_steps: int
    """Default receding horizon of evaluations: actions of a chunk executed before re-planning. 1
    re-plans every step (Pendulum-v1: 0.999 normalised, 0.857 executing 4 open-loop;
    InvertedPendulum-v5 0.946 against 0.808); executing 4 does better where demonstrations act
    several ways or pause (bimodal / pausing Reacher success 0.88 / 0.88 against 0.78 / 0.83;
    mean of 3 training seeds), and an evaluation may choose it. Not chosen from the data as act's
    is: the statistic act chooses by (``learning.train.execution``), measured on the sampled
    first action, was 0.30 / 0.63 / 0.60 on Pendulum-v1 by training seed against 0.56 / 0.64 /
    0.39 on bimodal Reacher, so it does not tell them apart for diffusion. Range [1, inf).
    Default 1."""
    temporal_ensemble: float | None
    """Default ACT-style temporal-ensembling weight of evaluations; null uses execute_steps. Range
    [0.0, 10.0]."""


class BcOptions(TypedDict, total=False):
    """Plain BC takes no options."""


class BcoOptions(TypedDict, total=False):
    """BCO(alpha): exploration, inverse dynamics, relabelling, cloning, ``iterations`` times."""
    exploration_episodes: int
    """Episodes explored per iteration (a random policy first, then the last iteration's). Range [1,
    10000]. Default 20."""
    iterations: int
    """BCO(alpha) rounds; 1 is plain BCO(0). Range [1, 50]. Default 1."""


class DaggerOptions(TypedDict, total=False):
    """DAgger: train, roll the expert/learner mixture out, relabel by the expert, aggregate."""
    iterations: int
    """Training rounds, iteration 0 (plain BC on the demonstrations) included; 1 is plain BC. Range
    [1, 50]. Default 5."""
    episodes_per_iteration: int
    """Episodes rolled out in each iteration after the first. Range [1, 1000]. Default 10."""
    beta: float
    """The expert acts with probability beta**i in iteration i. Range [0.0, 1.0]. Default 0.5."""


class AdversarialOptions(TypedDict, total=False):
    """Options of ``airl`` and ``gail``: SAC's (those of ``rl``) and the discriminator's."""
    env_steps: int
    """Env steps the learner takes (the job's progress counts them). Range [1000, 2000000]. Default
    30000."""
    learner: Literal["sac"]
    """The off-policy RL learner. Default "sac"."""
    random_steps: int
    """Uniform random steps before the learner acts (they also fill the replay buffer). Range [0,
    100000]. Default 1000."""
    round_steps: int
    """Env steps per round: a row of curves, a possible checkpoint (and discriminator updates).
    Range [100, 100000]. Default 1000."""
    rl_lr: float
    """Learning rate of the actor, critics and temperature (and discriminator). Range [1e-06, 0.1].
    Default 0.0003."""
    rl_batch_size: int
    """SAC's replay batch. Range [16, 4096]. Default 256."""
    disc_updates: int
    """Discriminator updates per round (each round: ``round_steps`` env steps). Range [1, 10000].
    Default 100."""
    demo_batch: int
    """Demonstration transitions (and as many learner ones) per discriminator batch. Range [16,
    4096]. Default 256."""
    gradient_penalty: float
    """Weight of the gradient penalty (||grad|| - 1)^2 on interpolated transitions. Range [0.0,
    1000.0]. Default 10.0."""
    bc_warm_start: bool
    """Start the actor's mean from BC on the demonstrations (with the job's config). Default false."""
    reward_normalization: bool
    """Divide the learner's rewards by the standard deviation of the replay buffer's rewards.
    Default true."""
    state_only: bool
    """AIRL: the reward depends on the state alone, so it transfers (GAIL: always (s, a)). Default
    true."""


class RlOptions(TypedDict, total=False):
    """Options of ``rl``: the interaction budget and SAC's settings."""
    env_steps: int
    """Env steps the learner takes (the job's progress counts them). Range [1000, 2000000]. Default
    30000."""
    learner: Literal["sac"]
    """The off-policy RL learner. Default "sac"."""
    random_steps: int
    """Uniform random steps before the learner acts (they also fill the replay buffer). Range [0,
    100000]. Default 1000."""
    round_steps: int
    """Env steps per round: a row of curves, a possible checkpoint (and discriminator updates).
    Range [100, 100000]. Default 1000."""
    rl_lr: float
    """Learning rate of the actor, critics and temperature (and discriminator). Range [1e-06, 0.1].
    Default 0.0003."""
    rl_batch_size: int
    """SAC's replay batch. Range [16, 4096]. Default 256."""


class TrainingJobCreate(TypedDict, total=False):
    """TrainingJobCreate"""
    dataset_id: str | None
    """The demonstrations to learn from (every algorithm but rl, which takes none)."""
    policy_name: Required[str]
    algorithm: Literal["bc", "bco", "dagger", "airl", "gail", "rl"]
    """bc: Behavioural cloning: supervised learning of the dataset's actions (any family, goal-
    conditioned datasets included).; bco: Behavioural cloning from observation: an inverse
    dynamics model learnt by exploring env_id labels an observation-only dataset, then BC
    (BCO(alpha) with iterations > 1).; dagger: DAgger: BC, then rounds of rollouts in env_id
    relabelled by its built-in expert and aggregated (needs an env with an expert).; airl:
    Adversarial inverse RL: a reward (state-only by default, so it transfers) learnt from the
    demonstrations while SAC explores env_id; the reward is kept with the version.; gail:
    Generative adversarial imitation with SAC in env_id: a discriminator's logit over (state,
    action) as the reward; kept with the version.; rl: RL (SAC) in env_id on a stored learned
    reward alone (reward: {policy, version}); no dataset: retrain after the dynamics change, or
    test a reward. Default "bc"."""
    preset: Literal["conservative", "standard", "aggressive"] | None
    """Starting sizes: conservative, standard, aggressive (standard without one)."""
    env_id: str | None
    reward: RewardRef | None
    """rl: the stored learned reward to train on (a version of an airl or gail job)."""
    config: TrainConfig
    """Training options, every one optional (defaults: the preset's, `standard` without one).
    `policy_type` picks the policy family (mlp, gmm, act, diffusion, default mlp); its own
    options sit next to the common ones. An option the family does not take is a 422 naming it."""
    options: AlgorithmOptions
    """The algorithm's options, every one optional (bc: none; bco: BcoOptions; dagger:
    DaggerOptions; airl: AdversarialOptions; gail: AdversarialOptions; rl: RlOptions); one the
    algorithm does not take is a 422 naming it."""


class EvaluationCreate(TypedDict, total=False):
    """EvaluationCreate"""
    policy: Required[str]
    version: int | str | None
    env_id: str | None
    episodes: int
    """Range [1, inf). Default 20."""
    seed: int
    """Range [0, 2147483647]. Default 0."""
    max_steps: int | None
    """Range [1, inf)."""
    execute_steps: int | None
    """Chunked policies. Receding horizon: actions of each chunk executed before re-planning
    (1..chunk size). Default: the policy's own (its config's execute_steps). Range [1, inf)."""
    temporal_ensemble: float | None
    """Chunked policies. ACT's weight m in exp(-m * i); None uses the receding horizon instead.
    Default: the policy's own (its config's temporal_ensemble). Range [0.0, 10.0]."""

TrainConfig = MlpTrainConfig | GmmTrainConfig | ActTrainConfig | DiffusionTrainConfig
AlgorithmOptions = BcOptions | BcoOptions | DaggerOptions | AdversarialOptions | RlOptions

POLICY_TYPES: tuple[str, ...] = ("mlp", "gmm", "act", "diffusion")
ALGORITHMS: tuple[str, ...] = ("bc", "bco", "dagger", "airl", "gail", "rl")
PRESETS: tuple[str, ...] = ("conservative", "standard", "aggressive")
COMMON_OPTIONS: tuple[str, ...] = (
    "hidden_dims", "activation", "lr", "batch_size", "epochs", "max_steps", "val_split", "dropout",
    "weight_decay", "ensemble_size", "augmentation", "noise_injection_std", "action_reg_coef",
    "normalize_observations", "bound_actions", "observation_mask", "keep_best", "ema_decay",
    "early_stopping_patience", "seed", "image_encoder", "random_shift", "camera_max_steps",
)
"""``config`` keys every policy family takes."""
FAMILY_OPTIONS: dict[str, tuple[str, ...]] = {
    "mlp": (),
    "gmm": ("num_modes", "nll_beta"),
    "act": (
        "chunk_size", "history", "d_model", "num_layers", "num_heads", "feedforward_dim", "cvae",
        "latent_dim", "kl_weight", "loss", "direct_head", "num_modes", "execute_steps",
        "temporal_ensemble",
    ),
    "diffusion": (
        "horizon", "history", "diffusion_steps", "sampling_steps", "num_samples", "execute_steps",
        "temporal_ensemble",
    ),
}
"""Each policy family's own ``config`` keys."""
ALGORITHM_OPTIONS: dict[str, tuple[str, ...]] = {
    "bc": (),
    "bco": ("exploration_episodes", "iterations"),
    "dagger": ("iterations", "episodes_per_iteration", "beta"),
    "airl": (
        "env_steps", "learner", "random_steps", "round_steps", "rl_lr", "rl_batch_size",
        "disc_updates", "demo_batch", "gradient_penalty", "bc_warm_start", "reward_normalization",
        "state_only",
    ),
    "gail": (
        "env_steps", "learner", "random_steps", "round_steps", "rl_lr", "rl_batch_size",
        "disc_updates", "demo_batch", "gradient_penalty", "bc_warm_start", "reward_normalization",
        "state_only",
    ),
    "rl": (
        "env_steps", "learner", "random_steps", "round_steps", "rl_lr", "rl_batch_size",
    ),
}
"""Each algorithm's ``options`` keys."""
