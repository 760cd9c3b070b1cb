"""The learning core, laid out by what it does.

``data`` (demonstrations, readers, quality warnings), ``envs`` (supported envs, compatibility,
experts, rollouts), ``models`` (policy networks), ``train`` (config, preparation, checkpoints),
``algos`` (bc, bco, dagger: what a job runs) and ``serving`` (Policy, ONNX export).
Plain Python + NumPy + PyTorch + Gymnasium. Imports nothing from ``app`` or ``worker``.
"""
