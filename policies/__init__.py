"""PyTorch side of taichi-quad: networks, losses, trainers, baselines and evaluation."""
