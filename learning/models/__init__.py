"""Policy networks, one module per family (``mlp``)."""
