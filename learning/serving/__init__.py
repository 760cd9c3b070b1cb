"""Trained policies: ``policy`` (``Policy``: load, predict) and ``export`` (ONNX)."""
