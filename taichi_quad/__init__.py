"""taichi-quad: a differentiable quadrotor simulator in Taichi, coupled to PyTorch."""
from .config import SimConfig
from .env import QuadEnv

__version__ = "0.1.0"
__all__ = ["SimConfig", "QuadEnv", "__version__"]
