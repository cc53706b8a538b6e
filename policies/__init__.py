"""PyTorch side of taichi-quad: networks, losses, trainers, baselines and evaluation."""

import taichi_quad  # noqa: E402,F401  (first: it sets torch's OpenMP spin before torch loads)
