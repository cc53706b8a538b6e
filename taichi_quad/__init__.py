"""taichi-quad: a differentiable quadrotor simulator in Taichi, coupled to PyTorch."""
import os as _os

_os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")  # keep stdout for our own output
from .config import SimConfig
from .env import QuadEnv
from .scene import Scene, load_scene, random_scenes, scene_family
from .render import NO_HIT_DEPTH, camera_rotation, depth_to_policy_input, render_depth
from .distance import nearest_point, obstacle_distance

__version__ = "0.1.0"
__all__ = ["SimConfig", "QuadEnv", "__version__",
           "Scene", "load_scene", "random_scenes", "scene_family",
           "NO_HIT_DEPTH", "camera_rotation", "depth_to_policy_input", "render_depth",
           "nearest_point", "obstacle_distance"]
