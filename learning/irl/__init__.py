"""Inverse RL: adversarial reward learning (AIRL, GAIL) with an off-policy RL learner (SAC)."""
