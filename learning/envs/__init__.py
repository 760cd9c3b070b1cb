"""Environments: ``registry`` (the supported envs, their spaces and success rules),
``compatibility`` (whether demonstrations fit an env), ``experts``, ``rollout`` (evaluate, collect)
and ``interactive`` (what the algorithms that act in an env share).
"""
