"""Deployment: `pilot` (the `Pilot`, one policy flying one drone from what a flight stack
measures), `export` (one policy step as ONNX or TorchScript, checked against PyTorch) and
`calibrate` (the simulator's drag, latency and thrust scale from a flight log, with an
example log in `calibration/`)."""
from .pilot import Pilot

__all__ = ["Pilot"]
