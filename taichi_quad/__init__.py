"""taichi-quad: a differentiable quadrotor simulator in Taichi, coupled to PyTorch."""
import os as _os

_os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")  # keep stdout for our own output
from ._ti import device, init
from .config import Airframe, SimConfig
from .distance import nearest_point, obstacle_distance
from .env import QuadEnv
from .eval_scenes import SCENE_FAMILIES, scene_family, scene_family_names
from .render import NO_HIT_DEPTH, camera_rotation, depth_to_policy_input, render_depth
from .scene import Scene, load_scene, save_scene
from .training_scenes import random_scenes

__version__ = "0.2.0"
__all__ = ["init", "device", "SimConfig", "Airframe", "QuadEnv", "__version__",
           "Scene", "load_scene", "save_scene", "random_scenes",
           "SCENE_FAMILIES", "scene_family", "scene_family_names",
           "NO_HIT_DEPTH", "camera_rotation", "depth_to_policy_input", "render_depth",
           "nearest_point", "obstacle_distance"]
