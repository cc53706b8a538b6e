"""taichi-quad: a differentiable quadrotor simulator in Taichi, coupled to PyTorch."""
import os as _os

_os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")  # keep stdout for our own output
from .config import SimConfig
from .env import QuadEnv

__version__ = "0.1.0"
__all__ = ["SimConfig", "QuadEnv", "__version__"]
