"""Training: ``config`` (TrainConfig, presets), ``preparation`` (split, normalise, tensors)
and ``checkpoints`` (resumable training state).
"""
