"""Batches of obstacle scenes as torch tensors, scene files, and scene generators.

A `Scene` holds B scenes with the same number of slots per obstacle type, so every
tensor is rectangular:

    spheres      [B, Ns, 4]  (x, y, z, r)
    cylinders    [B, Nc, 3]  (x, y, r)   vertical, infinite in z
    cylinders_h  [B, Nh, 3]  (x, z, r)   horizontal, axis along world y, infinite
    boxes        [B, Nb, 6]  (cx, cy, cz, hx, hy, hz) axis-aligned, centre and half extents
    ground_z     [B]          the ground is the half-space z < ground_z (-inf: no ground)
    ceiling_z    [B]          the ceiling is the half-space z > ceiling_z (+inf: none)
    sphere_velocities   [B, Ns, 3]  (vx, vy, vz), moved by `advance`
    cylinder_velocities [B, Nc, 2]  (vx, vy), moved by `advance`
    start, goal  [B, 3] or None

An *empty slot* is a row whose radius is <= 0 (boxes: any half extent <= 0). It can
never be hit by a ray nor be the nearest obstacle; generators use it to pad.

Other drones of a swarm group will join as a further obstacle type (flattened
ellipsoids): the packed layout below carries a type tag per row, so a new type is one
more tag and one more branch in each kernel, with no change to the other types.

Scene files are JSON objects with only these keys, all optional: `ground_z`,
`ceiling_z`, `spheres`, `cylinders`, `cylinders_h`, `boxes` (lists of rows as above),
`sphere_velocities` (one [vx, vy, vz] per sphere), `start`, `goal` ([x, y, z]), `name`.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass

import torch

# --- packed layout: one float tensor [B, 1 + N, PACK_WIDTH] per scene batch ---------------
# Row 0 is the header (ground_z, ceiling_z, 0, ...); rows 1.. are primitives
# (type, 6 parameters, bounding radius), spheres first, then vertical cylinders,
# horizontal cylinders, boxes. Empty slots have type PRIM_EMPTY.
PACK_WIDTH = 8
PRIM_EMPTY = -1
PRIM_SPHERE = 0       # x, y, z, r
PRIM_CYLINDER = 1     # x, y, r          (vertical)
PRIM_CYLINDER_H = 2   # x, z, r          (axis along y)
PRIM_BOX = 3          # cx, cy, cz, hx, hy, hz
HEADER_GROUND = 0
HEADER_CEILING = 1
ROW_TYPE = 0
ROW_BOUND = 7         # radius of a bounding sphere (spheres, boxes); cylinders: r

FILE_KEYS = ("ground_z", "ceiling_z", "spheres", "cylinders", "cylinders_h", "boxes",
             "sphere_velocities", "start", "goal", "name")
ROW_WIDTHS = {"spheres": 4, "cylinders": 3, "cylinders_h": 3, "boxes": 6, "sphere_velocities": 3}
ROW_FIELDS = {"spheres": "[x, y, z, r]", "cylinders": "[x, y, r]", "cylinders_h": "[x, z, r]",
              "boxes": "[cx, cy, cz, hx, hy, hz]", "sphere_velocities": "[vx, vy, vz]"}

TensorOrFloat = torch.Tensor | float


def _per_env(value, batch_size: int, dtype: torch.dtype, fill: float) -> torch.Tensor:
    """A per-environment scalar [B] from None (-> fill), a float or a tensor."""
    if value is None:
        return torch.full((batch_size,), fill, dtype=dtype)
    value = torch.as_tensor(value, dtype=dtype)
    if value.dim() == 0:
        return value.expand(batch_size).clone()
    if tuple(value.shape) != (batch_size,):
        raise ValueError(f"per-environment value must have shape [{batch_size}], got {list(value.shape)}")
    return value


@dataclass(frozen=True)
class Scene:
    """A batch of B scenes (see the module docstring for every field's shape).

    Build with `Scene.create(...)` (missing obstacle types become zero slots, missing
    ground/ceiling become +-inf), `Scene.from_dict`, `load_scene` or a generator.
    Immutable: `advance` and `to` return new scenes.
    """

    spheres: torch.Tensor
    cylinders: torch.Tensor
    cylinders_h: torch.Tensor
    boxes: torch.Tensor
    ground_z: torch.Tensor
    ceiling_z: torch.Tensor
    sphere_velocities: torch.Tensor
    cylinder_velocities: torch.Tensor
    start: torch.Tensor | None = None
    goal: torch.Tensor | None = None
    name: str = ""

    @staticmethod
    def create(spheres=None, cylinders=None, cylinders_h=None, boxes=None, ground_z=None,
               ceiling_z=None, sphere_velocities=None, cylinder_velocities=None, start=None,
               goal=None, name: str = "", batch_size: int | None = None,
               dtype: torch.dtype = torch.float64) -> Scene:
        """Assemble a scene batch; tensors given with a leading batch dim B (or without,
        for B = 1). ground_z / ceiling_z: None (absent), a float, or [B]."""
        given = {"spheres": (spheres, 4), "cylinders": (cylinders, 3),
                 "cylinders_h": (cylinders_h, 3), "boxes": (boxes, 6)}
        if batch_size is None:
            batch_size = 1
            for value, _width in given.values():
                if value is not None and torch.as_tensor(value).dim() == 3:
                    batch_size = torch.as_tensor(value).shape[0]
                    break
            for value in (start, goal):
                if value is not None and torch.as_tensor(value).dim() == 2:
                    batch_size = torch.as_tensor(value).shape[0]
        lists = {}
        for key, (value, width) in given.items():
            if value is None:
                lists[key] = torch.zeros(batch_size, 0, width, dtype=dtype)
                continue
            t = torch.as_tensor(value, dtype=dtype)
            if t.dim() == 2:
                t = t.unsqueeze(0).expand(batch_size, -1, -1)
            if t.dim() != 3 or t.shape[0] != batch_size or t.shape[2] != width:
                raise ValueError(f"{key} must have shape [{batch_size}, N, {width}], got {list(t.shape)}")
            lists[key] = t.contiguous()

        def velocities(value, key, n, width):
            if value is None:
                return torch.zeros(batch_size, n, width, dtype=dtype)
            t = torch.as_tensor(value, dtype=dtype)
            if t.dim() == 2:
                t = t.unsqueeze(0).expand(batch_size, -1, -1)
            if tuple(t.shape) != (batch_size, n, width):
                raise ValueError(f"{key} must have shape [{batch_size}, {n}, {width}], got {list(t.shape)}")
            return t.contiguous()

        def point(value, key):
            if value is None:
                return None
            t = torch.as_tensor(value, dtype=dtype)
            if t.dim() == 1:
                t = t.unsqueeze(0).expand(batch_size, -1)
            if tuple(t.shape) != (batch_size, 3):
                raise ValueError(f"{key} must have shape [{batch_size}, 3], got {list(t.shape)}")
            return t.contiguous()

        return Scene(
            spheres=lists["spheres"], cylinders=lists["cylinders"],
            cylinders_h=lists["cylinders_h"], boxes=lists["boxes"],
            ground_z=_per_env(ground_z, batch_size, dtype, -math.inf),
            ceiling_z=_per_env(ceiling_z, batch_size, dtype, math.inf),
            sphere_velocities=velocities(sphere_velocities, "sphere_velocities",
                                         lists["spheres"].shape[1], 3),
            cylinder_velocities=velocities(cylinder_velocities, "cylinder_velocities",
                                           lists["cylinders"].shape[1], 2),
            start=point(start, "start"), goal=point(goal, "goal"), name=name)

    # -- properties --------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        return self.spheres.shape[0]

    @property
    def dtype(self) -> torch.dtype:
        return self.spheres.dtype

    @property
    def num_primitives(self) -> int:
        """Slots of all obstacle types together (ground and ceiling not counted)."""
        return sum(x.shape[1] for x in (self.spheres, self.cylinders, self.cylinders_h, self.boxes))

    @property
    def has_motion(self) -> bool:
        """True if any sphere or vertical cylinder has a non-zero velocity."""
        return bool(self.sphere_velocities.any()) or bool(self.cylinder_velocities.any())

    def to(self, dtype: torch.dtype) -> Scene:
        conv = lambda x: None if x is None else x.to(dtype)
        return dataclasses.replace(self, **{f.name: conv(getattr(self, f.name))
                                            for f in dataclasses.fields(self) if f.name != "name"})

    def index(self, i: int) -> Scene:
        """Scene i of the batch, as a batch of one."""
        sl = lambda x: None if x is None else x[i:i + 1].clone()
        return dataclasses.replace(self, **{f.name: sl(getattr(self, f.name))
                                            for f in dataclasses.fields(self) if f.name != "name"})

    def repeat(self, batch_size: int) -> Scene:
        """A batch of one repeated `batch_size` times (so each copy can move on its own)."""
        if self.batch_size != 1:
            raise ValueError(f"repeat needs a scene batch of 1, got {self.batch_size}")
        rep = lambda x: None if x is None else x.expand(batch_size, *x.shape[1:]).clone()
        return dataclasses.replace(self, **{f.name: rep(getattr(self, f.name))
                                            for f in dataclasses.fields(self) if f.name != "name"})

    # -- moving obstacles ----------------------------------------------------------------
    def advance(self, dt: TensorOrFloat) -> Scene:
        """The scene dt seconds later: sphere centres += sphere_velocities * dt, vertical
        cylinder axes += cylinder_velocities * dt. dt: a float or a [B] tensor."""
        dt = torch.as_tensor(dt, dtype=self.dtype)
        if dt.dim() == 0:
            dt = dt.expand(self.batch_size)
        if tuple(dt.shape) != (self.batch_size,):
            raise ValueError(f"dt must be a float or have shape [{self.batch_size}], got {list(dt.shape)}")
        dt = dt[:, None, None]
        spheres = self.spheres.clone()
        spheres[..., :3] += self.sphere_velocities * dt
        cylinders = self.cylinders.clone()
        cylinders[..., :2] += self.cylinder_velocities * dt
        return dataclasses.replace(self, spheres=spheres, cylinders=cylinders)

    # -- the packed form the kernels read -----------------------------------------------------
    def packed(self) -> torch.Tensor:
        """[B, 1 + N, PACK_WIDTH], contiguous, in the scene's dtype (cached: scenes are
        immutable). See PRIM_* for the row layout."""
        cached = self.__dict__.get("_packed")
        if cached is not None:
            return cached
        B, dtype = self.batch_size, self.dtype
        header = torch.zeros(B, 1, PACK_WIDTH, dtype=dtype)
        header[:, 0, HEADER_GROUND] = self.ground_z
        header[:, 0, HEADER_CEILING] = self.ceiling_z
        blocks = [header]
        for prim_type, rows in ((PRIM_SPHERE, self.spheres), (PRIM_CYLINDER, self.cylinders),
                                (PRIM_CYLINDER_H, self.cylinders_h), (PRIM_BOX, self.boxes)):
            n = rows.shape[1]
            block = torch.zeros(B, n, PACK_WIDTH, dtype=dtype)
            block[..., 1:1 + rows.shape[2]] = rows
            if prim_type == PRIM_BOX:
                valid = (rows[..., 3:6] > 0).all(dim=-1)
                block[..., ROW_BOUND] = rows[..., 3:6].norm(dim=-1)
            else:
                radius = rows[..., -1]
                valid = radius > 0
                block[..., ROW_BOUND] = radius
            block[..., ROW_TYPE] = torch.where(valid, float(prim_type), float(PRIM_EMPTY))
            blocks.append(block)
        packed = torch.cat(blocks, dim=1).contiguous()
        object.__setattr__(self, "_packed", packed)
        return packed

    # -- files ----------------------------------------------------------------------------
    @staticmethod
    def from_dict(d: dict, dtype: torch.dtype = torch.float64) -> Scene:
        """A batch of one scene from a scene-file dict. Raises ValueError naming the key
        (and row) of anything malformed."""
        if not isinstance(d, dict):
            raise ValueError(f"a scene must be a JSON object, got {type(d).__name__}")
        unknown = [k for k in d if k not in FILE_KEYS]
        if unknown:
            raise ValueError(f"unknown scene key(s) {unknown}; allowed: {list(FILE_KEYS)}")
        rows = {}
        for key, width in ROW_WIDTHS.items():
            if key not in d:
                continue
            value = d[key]
            if not isinstance(value, list):
                raise ValueError(f"scene key '{key}' must be a list of rows {ROW_FIELDS[key]}")
            for i, row in enumerate(value):
                if (not isinstance(row, (list, tuple)) or len(row) != width
                        or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in row)):
                    raise ValueError(f"scene key '{key}' row {i}: expected {width} numbers "
                                     f"{ROW_FIELDS[key]}, got {row!r}")
                if not all(math.isfinite(x) for x in row):
                    raise ValueError(f"scene key '{key}' row {i}: non-finite value in {row!r}")
                if key in ("spheres", "cylinders", "cylinders_h") and row[-1] < 0:
                    raise ValueError(f"scene key '{key}' row {i}: negative radius {row[-1]}")
                if key == "boxes" and min(row[3:]) < 0:
                    raise ValueError(f"scene key 'boxes' row {i}: negative half extent in {row!r}")
            rows[key] = torch.tensor(value, dtype=dtype).reshape(1, len(value), width)
        if "sphere_velocities" in rows:
            n_s = rows["spheres"].shape[1] if "spheres" in rows else 0
            if rows["sphere_velocities"].shape[1] != n_s:
                raise ValueError(f"scene key 'sphere_velocities' has {rows['sphere_velocities'].shape[1]} "
                                 f"rows but 'spheres' has {n_s}")
        scalars = {}
        for key in ("ground_z", "ceiling_z"):
            if key in d and d[key] is not None:
                x = d[key]
                if not isinstance(x, (int, float)) or isinstance(x, bool) or not math.isfinite(x):
                    raise ValueError(f"scene key '{key}' must be a finite number, got {x!r}")
                scalars[key] = float(x)
        points = {}
        for key in ("start", "goal"):
            if key in d:
                x = d[key]
                if (not isinstance(x, (list, tuple)) or len(x) != 3
                        or not all(isinstance(c, (int, float)) and not isinstance(c, bool)
                                   and math.isfinite(c) for c in x)):
                    raise ValueError(f"scene key '{key}' must be [x, y, z] (3 finite numbers), got {x!r}")
                points[key] = torch.tensor([x], dtype=dtype)
        name = d.get("name", "")
        if not isinstance(name, str):
            raise ValueError(f"scene key 'name' must be a string, got {name!r}")
        return Scene.create(spheres=rows.get("spheres"), cylinders=rows.get("cylinders"),
                            cylinders_h=rows.get("cylinders_h"), boxes=rows.get("boxes"),
                            ground_z=scalars.get("ground_z"), ceiling_z=scalars.get("ceiling_z"),
                            sphere_velocities=rows.get("sphere_velocities"),
                            start=points.get("start"), goal=points.get("goal"), name=name,
                            batch_size=1, dtype=dtype)

    def to_dict(self, i: int = 0) -> dict:
        """Scene i of the batch as a scene-file dict (empty slots and absent ground or
        ceiling left out; vertical cylinder velocities have no file key and are dropped)."""
        d: dict = {}
        if self.name:
            d["name"] = self.name
        g, c = float(self.ground_z[i]), float(self.ceiling_z[i])
        if math.isfinite(g):
            d["ground_z"] = g
        if math.isfinite(c):
            d["ceiling_z"] = c
        keep_s = self.spheres[i, :, 3] > 0
        for key, rows, keep in (("spheres", self.spheres[i], keep_s),
                                ("cylinders", self.cylinders[i], self.cylinders[i, :, 2] > 0),
                                ("cylinders_h", self.cylinders_h[i], self.cylinders_h[i, :, 2] > 0),
                                ("boxes", self.boxes[i], (self.boxes[i, :, 3:] > 0).all(-1))):
            if keep.any():
                d[key] = rows[keep].tolist()
        if keep_s.any() and (self.sphere_velocities[i][keep_s] != 0).any():
            d["sphere_velocities"] = self.sphere_velocities[i][keep_s].tolist()
        for key, x in (("start", self.start), ("goal", self.goal)):
            if x is not None:
                d[key] = x[i].tolist()
        return d


def load_scene(path: str, dtype: torch.dtype = torch.float64) -> Scene:
    """Read a JSON scene file (a batch of one). A bare name like "forest_small" is
    looked up in the package's `scenes/` folder."""
    if not os.path.exists(path):
        bundled = os.path.join(os.path.dirname(__file__), "scenes", path if path.endswith(".json") else path + ".json")
        if os.path.exists(bundled):
            path = bundled
    with open(path) as f:
        try:
            d = json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON: {e}") from e
    return Scene.from_dict(d, dtype=dtype)


def save_scene(scene: Scene, path: str, i: int = 0) -> None:
    with open(path, "w") as f:
        json.dump(scene.to_dict(i), f, indent=1)


# ========================= the training distribution =================================
NUM_SPHERES = 30
NUM_BOXES = 30
NUM_CYLINDERS = 30
NUM_CYLINDERS_H = 2
SPHERE_RADIUS = (0.4, 0.6)
BOX_HALF_SIZE = (0.2, 0.3)
CYLINDER_RADIUS = (0.05, 0.4)
GROUND_Z = -1.0
START_Z = (-0.5, 0.5)
START_GOAL_Y = (-3.0, 3.0)
CEILING_Z = (2.0, 3.0)
"""Roof height when a scene has one (half of them)."""
OBSTACLE_TOP_Z = 3.0
"""Obstacle centres are drawn in z in [GROUND_Z, ceiling or OBSTACLE_TOP_Z]."""
ROOF_PROBABILITY = 0.5
CORRIDOR_LENGTH = 8.0
"""Corridor length (m) at max speed <= 1.5; scaled by max(1, v_max - 0.5) above."""
CORRIDOR_HALF_WIDTH = 9.0
MAX_SPEED_RANGE = (0.75, 3.25)
"""v_max of an episode ~ U(MAX_SPEED_RANGE) x speed multiplier."""
START_CLEARANCE = 1.0
"""Every obstacle surface is at least this far (m) from start and goal."""
MAX_OBSTACLE_EXTENT = 0.6
"""Largest distance from an obstacle's centre (axis) to its surface in the training set
(sphere r 0.6; box half diagonal 0.3 sqrt 3 = 0.52; cylinder r 0.4)."""
GATE_SIZE = (1.0, 1.5)
"""Side (m) of a gate's square opening."""
GATE_WALL_HALF_THICKNESS = 0.1
GATE_OBSTACLE_CLEARANCE = 1.5
"""Random obstacles with centre closer than this to the gate opening are removed."""
BUMP_RADIUS = (0.5, 1.5)
BUMP_SINK = 0.7
"""A ground bump is a sphere of radius r centred BUMP_SINK r below the ground."""


def _uniform(generator, shape, low, high, dtype=torch.float64):
    return low + (high - low) * torch.rand(*shape, generator=generator, dtype=dtype)


def _draw_max_speed(batch_size, generator, max_speed, speed_multiplier):
    if max_speed is None:
        return _uniform(generator, (batch_size,), *MAX_SPEED_RANGE) * speed_multiplier
    return _per_env(max_speed, batch_size, torch.float64, 0.0)


def corridor_length(max_speed: torch.Tensor) -> torch.Tensor:
    """[B] corridor length L = CORRIDOR_LENGTH x max(1, v_max - 0.5) (m)."""
    return CORRIDOR_LENGTH * (max_speed - 0.5).clamp_min(1.0)


def _start_goal(batch_size, generator, length):
    """Start at x = 0, goal beyond the corridor [x0, x0 + L], x0 = clearance + extent."""
    x0 = START_CLEARANCE + MAX_OBSTACLE_EXTENT
    start = torch.stack([torch.zeros(batch_size, dtype=torch.float64),
                         _uniform(generator, (batch_size,), *START_GOAL_Y),
                         _uniform(generator, (batch_size,), *START_Z)], dim=1)
    goal = torch.stack([x0 + length + x0,
                        _uniform(generator, (batch_size,), *START_GOAL_Y),
                        _uniform(generator, (batch_size,), *START_Z)], dim=1)
    return start, goal, x0


def _corridor_xy(generator, batch_size, n, x0, length):
    x = x0 + length[:, None] * torch.rand(batch_size, n, generator=generator, dtype=torch.float64)
    y = _uniform(generator, (batch_size, n), -CORRIDOR_HALF_WIDTH, CORRIDOR_HALF_WIDTH)
    return x, y


def _rotate_yaw(scene_parts: dict, start, goal, yaw):
    """Rotate positions about the vertical axis through each start by yaw [B]."""
    c, s = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]

    def rot(x, y):
        dx, dy = x - start[:, 0:1], y - start[:, 1:2]
        return start[:, 0:1] + c * dx - s * dy, start[:, 1:2] + s * dx + c * dy

    for key in ("spheres", "cylinders", "boxes"):
        rows = scene_parts[key].clone()
        rows[..., 0], rows[..., 1] = rot(rows[..., 0], rows[..., 1])
        scene_parts[key] = rows
    for key in ("sphere_velocities", "cylinder_velocities"):
        if key in scene_parts:
            v = scene_parts[key].clone()
            vx, vy = v[..., 0].clone(), v[..., 1].clone()
            v[..., 0], v[..., 1] = c * vx - s * vy, s * vx + c * vy
            scene_parts[key] = v
    # Horizontal cylinders keep their world-y axis (the layout has no other); the point
    # where each crossed the start's y is rotated. Bars that then pass the start closer
    # (or the goal) than the clearance are removed.
    gx, gy = rot(goal[:, 0:1], goal[:, 1:2])
    goal = torch.cat([gx, gy, goal[:, 2:3]], dim=1)
    hc = scene_parts["cylinders_h"].clone()
    hx, _ = rot(hc[..., 0], start[:, 1:2].expand_as(hc[..., 0]))
    hc[..., 0] = hx
    for point in (start, goal):
        gap = torch.hypot(hx - point[:, 0:1], hc[..., 1] - point[:, 2:3]) - hc[..., 2]
        hc[..., 2] = torch.where(gap < START_CLEARANCE, torch.zeros_like(gap), hc[..., 2])
    scene_parts["cylinders_h"] = hc
    return scene_parts, goal


def random_scenes(batch_size: int, generator: torch.Generator | None = None,
                  max_speed: TensorOrFloat | None = None, speed_multiplier: float = 1.0,
                  gates: bool = False, ground_bumps: int = 0, yaw_rotation: bool = False,
                  roof_probability: float = ROOF_PROBABILITY,
                  num_spheres: int = NUM_SPHERES, num_boxes: int = NUM_BOXES,
                  num_cylinders: int = NUM_CYLINDERS, num_cylinders_h: int = NUM_CYLINDERS_H,
                  dtype: torch.dtype = torch.float32):
    """B scenes of the training distribution (REFERENCE.md "Scenes").

    Per scene: `num_spheres` spheres (r ~ U(0.4, 0.6)), `num_boxes` boxes (each half
    extent ~ U(0.2, 0.3)), `num_cylinders` vertical cylinders and `num_cylinders_h`
    horizontal ones (r ~ U(0.05, 0.4)), ground at z = -1, a roof at z ~ U(2, 3) with
    probability `roof_probability`. Centres are uniform over the corridor
    x in [x0, x0 + L] (x0 = 1.6 m, L = 8 m x max(1, v_max - 0.5)), y in [-9, 9],
    z in [ground, roof or 3]. Start (x = 0) and goal (x = 2 x0 + L) lie on opposite
    sides, y ~ U(-3, 3), z ~ U(-0.5, 0.5); every obstacle surface is >= 1 m from both.
    v_max ~ U(0.75, 3.25) x speed_multiplier unless `max_speed` (float or [B]) is given.

    Options: `gates` adds a wall across the corridor's middle with a square opening
    (1-1.5 m) on the start-goal line, 4 more boxes (obstacles near the opening are
    removed); `ground_bumps` adds that many half-sunk spheres (r ~ U(0.5, 1.5)) to the
    sphere list; `yaw_rotation` rotates the whole scene about the start by a yaw
    ~ U(-pi, pi): box centres rotate but boxes stay axis-aligned; horizontal cylinders
    keep their world-y axis through their rotated crossing point (any then passing
    within 1 m of the start or goal are removed).

    Returns (scene, start [B, 3], goal [B, 3], max_speed [B]), all in `dtype`; the
    scene also carries start and goal. Deterministic given the generator's state.
    """
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    B = batch_size
    v_max = _draw_max_speed(B, g, max_speed, speed_multiplier)
    length = corridor_length(v_max)
    start, goal, x0 = _start_goal(B, g, length)
    has_roof = torch.rand(B, generator=g, dtype=torch.float64) < roof_probability
    ceiling = torch.where(has_roof, _uniform(g, (B,), *CEILING_Z), torch.full((B,), math.inf, dtype=torch.float64))
    top = torch.where(has_roof, ceiling, torch.full((B,), OBSTACLE_TOP_Z, dtype=torch.float64))[:, None]
    ground = torch.full((B,), GROUND_Z, dtype=torch.float64)

    def z_draw(n):
        return GROUND_Z + (top - GROUND_Z) * torch.rand(B, n, generator=g, dtype=torch.float64)

    x, y = _corridor_xy(g, B, num_spheres, x0, length)
    spheres = torch.stack([x, y, z_draw(num_spheres), _uniform(g, (B, num_spheres), *SPHERE_RADIUS)], -1)
    x, y = _corridor_xy(g, B, num_boxes, x0, length)
    boxes = torch.cat([torch.stack([x, y, z_draw(num_boxes)], -1),
                       _uniform(g, (B, num_boxes, 3), *BOX_HALF_SIZE)], -1)
    x, y = _corridor_xy(g, B, num_cylinders, x0, length)
    cylinders = torch.stack([x, y, _uniform(g, (B, num_cylinders), *CYLINDER_RADIUS)], -1)
    x, _ = _corridor_xy(g, B, num_cylinders_h, x0, length)
    cylinders_h = torch.stack([x, z_draw(num_cylinders_h),
                               _uniform(g, (B, num_cylinders_h), *CYLINDER_RADIUS)], -1)

    if gates:
        gate_x = x0 + 0.5 * length
        frac = (gate_x - start[:, 0]) / (goal[:, 0] - start[:, 0])
        centre = start + frac[:, None] * (goal - start)
        side = _uniform(g, (B,), *GATE_SIZE)
        spheres, boxes, cylinders, cylinders_h = _clear_around(
            centre, GATE_OBSTACLE_CLEARANCE + 0.5 * side, spheres, boxes, cylinders, cylinders_h)
        wall = gate_wall_boxes(gate_x, centre[:, 1], centre[:, 2], side, ground, top[:, 0])
        boxes = torch.cat([boxes, wall], dim=1)
    if ground_bumps > 0:
        x, y = _corridor_xy(g, B, ground_bumps, x0, length)
        r = _uniform(g, (B, ground_bumps), *BUMP_RADIUS)
        bumps = torch.stack([x, y, GROUND_Z - BUMP_SINK * r, r], -1)
        spheres = torch.cat([spheres, bumps], dim=1)

    parts = {"spheres": spheres, "boxes": boxes, "cylinders": cylinders, "cylinders_h": cylinders_h}
    if yaw_rotation:
        yaw = _uniform(g, (B,), -math.pi, math.pi)
        parts, goal = _rotate_yaw(parts, start, goal, yaw)
    scene = Scene.create(**parts, ground_z=ground, ceiling_z=ceiling, start=start, goal=goal,
                         name="random", batch_size=B, dtype=dtype)
    return scene, start.to(dtype), goal.to(dtype), v_max.to(dtype)


def _clear_around(centre, radius, spheres, boxes, cylinders, cylinders_h):
    """Empty the slots of obstacles whose centre (axis) is within `radius` [B] of
    `centre` [B, 3]."""
    r = radius[:, None]
    near = (spheres[..., :3] - centre[:, None]).norm(dim=-1) < r
    spheres = spheres.clone()
    spheres[..., 3][near] = 0.0
    near = (boxes[..., :3] - centre[:, None]).norm(dim=-1) < r
    boxes = boxes.clone()
    boxes[..., 3:][near] = 0.0
    near = (cylinders[..., :2] - centre[:, None, :2]).norm(dim=-1) < r
    cylinders = cylinders.clone()
    cylinders[..., 2][near] = 0.0
    near = torch.hypot(cylinders_h[..., 0] - centre[:, 0:1], cylinders_h[..., 1] - centre[:, 2:3]) < r
    cylinders_h = cylinders_h.clone()
    cylinders_h[..., 2][near] = 0.0
    return spheres, boxes, cylinders, cylinders_h


def gate_wall_boxes(wall_x, hole_y, hole_z, side, ground_z, top_z) -> torch.Tensor:
    """[B, 4, 6]: a wall across the corridor at x = wall_x (each arg [B] or float) from
    y = -9 to 9 and z = ground to top, with a square opening of `side` centred at
    (hole_y, hole_z): boxes left, right, below and above the opening."""
    B = side.shape[0]
    f = lambda v: torch.as_tensor(v, dtype=torch.float64).expand(B)
    wall_x, hole_y, hole_z, ground_z, top_z = map(f, (wall_x, hole_y, hole_z, ground_z, top_z))
    y_lo, y_hi = hole_y - 0.5 * side, hole_y + 0.5 * side
    z_lo, z_hi = hole_z - 0.5 * side, hole_z + 0.5 * side
    w = CORRIDOR_HALF_WIDTH
    t = torch.full((B,), GATE_WALL_HALF_THICKNESS, dtype=torch.float64)

    def box(y0, y1, z0, z1):
        return torch.stack([wall_x, 0.5 * (y0 + y1), 0.5 * (z0 + z1), t,
                            (0.5 * (y1 - y0)).clamp_min(0), (0.5 * (z1 - z0)).clamp_min(0)], -1)

    full_w = torch.full((B,), w, dtype=torch.float64)
    return torch.stack([box(-full_w, y_lo, ground_z, top_z), box(y_hi, full_w, ground_z, top_z),
                        box(y_lo, y_hi, ground_z, z_lo), box(y_lo, y_hi, z_hi, top_z)], dim=1)


# ========================= evaluation families ========================================
FOREST_TRUNKS = 45
FOREST_TRUNK_RADIUS = (0.1, 0.3)
FOREST_HALF_WIDTH = 6.0
FOREST_BRANCHES = 30
FOREST_BRANCH_RADIUS = (0.2, 0.35)
FOREST_BRANCH_Z = (-0.6, 1.0)
URBAN_BUILDINGS = 12
URBAN_BUILDING_HALF_XY = (0.8, 2.0)
URBAN_BUILDING_HALF_Z = (2.0, 5.0)
URBAN_POLES = 20
URBAN_POLE_RADIUS = (0.05, 0.12)
URBAN_BARS = 6
URBAN_BAR_RADIUS = (0.05, 0.15)
URBAN_BAR_Z = (0.8, 2.0)
DYNAMIC_MOVERS = 10
DYNAMIC_MOVER_RADIUS = (0.3, 0.6)
DYNAMIC_MOVER_SPEED = (0.5, 1.5)
DYNAMIC_CROSSING_TIME = (0.3, 1.0)
"""A mover crosses the start-goal line at this fraction of the nominal flight time
distance / v_max."""


def _forest(B, g, v_max, dtype):
    """Dense vertical trunks (45 in 8 m x 12 m, r 0.1-0.3: twice the training density)
    and low branches (30 spheres hugging the trunks at z -0.6..1.0); no boxes, no roof."""
    length = corridor_length(v_max)
    start, goal, x0 = _start_goal(B, g, length)
    x = x0 + length[:, None] * torch.rand(B, FOREST_TRUNKS, generator=g, dtype=torch.float64)
    y = _uniform(g, (B, FOREST_TRUNKS), -FOREST_HALF_WIDTH, FOREST_HALF_WIDTH)
    trunk_r = _uniform(g, (B, FOREST_TRUNKS), *FOREST_TRUNK_RADIUS)
    cylinders = torch.stack([x, y, trunk_r], -1)
    host = torch.randint(0, FOREST_TRUNKS, (B, FOREST_BRANCHES), generator=g)
    r = _uniform(g, (B, FOREST_BRANCHES), *FOREST_BRANCH_RADIUS)
    angle = _uniform(g, (B, FOREST_BRANCHES), -math.pi, math.pi)
    offset = trunk_r.gather(1, host) + 0.5 * r
    bx = x.gather(1, host) + offset * torch.cos(angle)
    by = y.gather(1, host) + offset * torch.sin(angle)
    spheres = torch.stack([bx, by, _uniform(g, (B, FOREST_BRANCHES), *FOREST_BRANCH_Z), r], -1)
    # Branches may hang out of the corridor towards the start: keep the clearance.
    gap = (spheres[..., :3] - start[:, None]).norm(dim=-1) - r
    spheres[..., 3] = torch.where(gap < START_CLEARANCE, torch.zeros_like(r), r)
    scene = Scene.create(spheres=spheres, cylinders=cylinders, ground_z=GROUND_Z, start=start,
                         goal=goal, name="forest", batch_size=B, dtype=dtype)
    return scene, start, goal


def _urban(B, g, v_max, dtype):
    """Large box buildings standing on the ground (half extents 0.8-2 m, 4-10 m tall),
    thin poles (r 0.05-0.12) and overhead bars (horizontal cylinders at z 0.8-2):
    obstacles far larger and far thinner than in training."""
    length = corridor_length(v_max)
    start, goal, x0 = _start_goal(B, g, length)
    half_xy = _uniform(g, (B, URBAN_BUILDINGS, 2), *URBAN_BUILDING_HALF_XY)
    half_z = _uniform(g, (B, URBAN_BUILDINGS, 1), *URBAN_BUILDING_HALF_Z)
    x = START_CLEARANCE + half_xy[..., 0] + length[:, None] * torch.rand(B, URBAN_BUILDINGS, generator=g,
                                                                        dtype=torch.float64)
    y = _uniform(g, (B, URBAN_BUILDINGS), -CORRIDOR_HALF_WIDTH, CORRIDOR_HALF_WIDTH)
    boxes = torch.cat([torch.stack([x, y], -1), GROUND_Z + half_z, half_xy, half_z], -1)
    # The goal must stay clear: drop buildings within the clearance of it.
    lo, hi = boxes[..., :3] - boxes[..., 3:], boxes[..., :3] + boxes[..., 3:]
    goal_gap = (goal[:, None] - goal[:, None].clamp(lo, hi)).norm(dim=-1)
    boxes[..., 3:][goal_gap < START_CLEARANCE] = 0.0
    x, y = _corridor_xy(g, B, URBAN_POLES, x0, length)
    cylinders = torch.stack([x, y, _uniform(g, (B, URBAN_POLES), *URBAN_POLE_RADIUS)], -1)
    x, _ = _corridor_xy(g, B, URBAN_BARS, x0, length)
    cylinders_h = torch.stack([x, _uniform(g, (B, URBAN_BARS), *URBAN_BAR_Z),
                               _uniform(g, (B, URBAN_BARS), *URBAN_BAR_RADIUS)], -1)
    scene = Scene.create(boxes=boxes, cylinders=cylinders, cylinders_h=cylinders_h, ground_z=GROUND_Z,
                         start=start, goal=goal, name="urban", batch_size=B, dtype=dtype)
    return scene, start, goal


def _dynamic(B, g, v_max, dtype):
    """Half the training obstacles, static, plus 10 moving spheres (r 0.3-0.6) that
    cross the start-goal line sideways (along +-y at 0.5-1.5 m/s) at 30-100 % of the
    nominal flight time: the path is blocked at times, not places. Needs
    `Scene.advance(dt)` every step."""
    static, start, goal, _ = random_scenes(B, g, max_speed=v_max, num_spheres=NUM_SPHERES // 2,
                                           num_boxes=NUM_BOXES // 2, num_cylinders=NUM_CYLINDERS // 2,
                                           dtype=torch.float64)
    start, goal = start.double(), goal.double()
    flight_time = (goal - start).norm(dim=1) / v_max
    frac = _uniform(g, (B, DYNAMIC_MOVERS), 0.2, 0.9)
    crossing = start[:, None] + frac[..., None] * (goal - start)[:, None]
    t_cross = flight_time[:, None] * _uniform(g, (B, DYNAMIC_MOVERS), *DYNAMIC_CROSSING_TIME)
    direction = torch.where(torch.rand(B, DYNAMIC_MOVERS, generator=g) < 0.5, -1.0, 1.0).double()
    speed = direction * _uniform(g, (B, DYNAMIC_MOVERS), *DYNAMIC_MOVER_SPEED)
    velocity = torch.zeros(B, DYNAMIC_MOVERS, 3, dtype=torch.float64)
    velocity[..., 1] = speed
    centre = crossing - velocity * t_cross[..., None]
    movers = torch.cat([centre, _uniform(g, (B, DYNAMIC_MOVERS, 1), *DYNAMIC_MOVER_RADIUS)], -1)
    spheres = torch.cat([static.spheres, movers], dim=1)
    velocities = torch.cat([static.sphere_velocities, velocity], dim=1)
    scene = dataclasses.replace(static, spheres=spheres, sphere_velocities=velocities, name="dynamic").to(dtype)
    return scene, start, goal


def _gate(B, g, v_max, dtype):
    """One wall across the corridor (y -9..9, ground to roof or 3 m) with a single
    square opening of 1-1.5 m on the start-goal line, nothing else: everything but one
    hole is blocked, unlike the scattered training obstacles."""
    length = corridor_length(v_max)
    start, goal, x0 = _start_goal(B, g, length)
    has_roof = torch.rand(B, generator=g, dtype=torch.float64) < ROOF_PROBABILITY
    ceiling = torch.where(has_roof, _uniform(g, (B,), *CEILING_Z), torch.full((B,), math.inf, dtype=torch.float64))
    top = torch.where(has_roof, ceiling, torch.full((B,), OBSTACLE_TOP_Z, dtype=torch.float64))
    wall_x = x0 + length * _uniform(g, (B,), 0.3, 0.7)
    frac = (wall_x - start[:, 0]) / (goal[:, 0] - start[:, 0])
    centre = start + frac[:, None] * (goal - start)
    side = _uniform(g, (B,), *GATE_SIZE)
    boxes = gate_wall_boxes(wall_x, centre[:, 1], centre[:, 2], side, GROUND_Z, top)
    scene = Scene.create(boxes=boxes, ground_z=GROUND_Z, ceiling_z=ceiling, start=start, goal=goal,
                         name="gate", batch_size=B, dtype=dtype)
    return scene, start, goal


def _random_family(B, g, v_max, dtype):
    scene, start, goal, _ = random_scenes(B, g, max_speed=v_max, dtype=dtype)
    return scene, start, goal


SCENE_FAMILIES = {"random": _random_family, "forest": _forest, "urban": _urban,
                  "dynamic": _dynamic, "gate": _gate}


def scene_family(name: str, batch_size: int, generator: torch.Generator | None = None,
                 max_speed: TensorOrFloat | None = None, speed_multiplier: float = 1.0,
                 dtype: torch.dtype = torch.float32):
    """B evaluation scenes of family `name` (see SCENE_FAMILIES; each generator's
    docstring says how it differs from training). Returns the same as `random_scenes`:
    (scene, start [B, 3], goal [B, 3], max_speed [B]). Deterministic given the generator."""
    if name not in SCENE_FAMILIES:
        raise ValueError(f"unknown scene family {name!r}; known: {sorted(SCENE_FAMILIES)}")
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    v_max = _draw_max_speed(batch_size, g, max_speed, speed_multiplier)
    scene, start, goal = SCENE_FAMILIES[name](batch_size, g, v_max, dtype)
    return scene.to(dtype), start.to(dtype), goal.to(dtype), v_max.to(dtype)
