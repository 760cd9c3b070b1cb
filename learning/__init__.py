"""The learning core: demonstrations, networks, training, experts and rollouts.

Plain Python + NumPy + PyTorch + Gymnasium. Imports nothing from ``app`` or ``worker``.
"""
