"""Environments: ``registry`` (the supported envs, their spaces and success rules),
``compatibility`` (whether demonstrations fit an env), ``experts``, ``rollout`` (evaluate, collect),
``chunk_execution`` (how rollouts execute action chunks), ``demonstrators`` (human-like
bimodal and pausing demonstrators built from the experts) and ``interactive`` (what the
algorithms that act in an env share).
"""
