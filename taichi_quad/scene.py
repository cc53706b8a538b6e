"""Batches of obstacle scenes as torch tensors, their packed layout, and scene files.

The generators live elsewhere: the training distribution in `training_scenes`, the
evaluation families in `eval_scenes`.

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
import operator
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
MAX_COORDINATE = 1e6
"""|x| (m, m/s) allowed for any scene number: beyond it float32 geometry loses all precision."""
MAX_SCENE_FILE_BYTES = 64 << 20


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
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 0:
            raise ValueError(f"batch_size must be an integer >= 0, got {batch_size!r}")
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

        if not isinstance(name, str):
            raise ValueError(f"name must be a string, got {name!r}")
        scene = Scene(
            spheres=lists["spheres"], cylinders=lists["cylinders"],
            cylinders_h=lists["cylinders_h"], boxes=lists["boxes"],
            ground_z=_per_env(ground_z, batch_size, dtype, -math.inf),
            ceiling_z=_per_env(ceiling_z, batch_size, dtype, math.inf),
            sphere_velocities=velocities(sphere_velocities, "sphere_velocities",
                                         lists["spheres"].shape[1], 3),
            cylinder_velocities=velocities(cylinder_velocities, "cylinder_velocities",
                                           lists["cylinders"].shape[1], 2),
            start=point(start, "start"), goal=point(goal, "goal"), name=name)
        scene.check_values()
        return scene

    def check_values(self) -> None:
        """What `from_dict` checks of a file, for any scene batch: every number finite and
        within MAX_COORDINATE, no negative radius or half extent; ground_z may be -inf
        (no ground) and ceiling_z +inf (no ceiling), nothing else infinite. ValueError
        names the field, scene and row."""
        for key in ("spheres", "cylinders", "cylinders_h", "boxes", "sphere_velocities",
                    "cylinder_velocities", "start", "goal"):
            t = getattr(self, key)
            if t is None or t.numel() == 0:
                continue
            bad = ~torch.isfinite(t) | (t.abs() > MAX_COORDINATE)
            if bool(bad.any()):
                where = bad.nonzero()[0].tolist()
                row = f" row {where[1]}" if t.dim() == 3 else ""
                raise ValueError(f"{key} of scene {where[0]}{row}: {t[tuple(where[:-1])].tolist()} "
                                 f"has a non-finite value or one beyond +-{MAX_COORDINATE:g}")
        for key, sizes in (("spheres", slice(3, 4)), ("cylinders", slice(2, 3)), ("cylinders_h", slice(2, 3)),
                           ("boxes", slice(3, 6))):
            t = getattr(self, key)
            if t.numel() and bool((t[..., sizes] < 0).any()):
                b, i = (t[..., sizes] < 0).any(dim=-1).nonzero()[0].tolist()
                what = "half extent" if key == "boxes" else "radius"
                raise ValueError(f"{key} of scene {b} row {i}: negative {what} in {t[b, i].tolist()}")
        for key, allowed in (("ground_z", -math.inf), ("ceiling_z", math.inf)):
            t = getattr(self, key)
            bad = ~((torch.isfinite(t) & (t.abs() <= MAX_COORDINATE)) | (t == allowed))
            if bool(bad.any()):
                b = int(bad.nonzero()[0, 0])
                raise ValueError(f"{key} of scene {b} is {t[b].item()}: must be a finite number within "
                                 f"+-{MAX_COORDINATE:g} or {allowed} (absent)")
        inverted = self.ground_z >= self.ceiling_z
        if bool(inverted.any()):
            b = int(inverted.nonzero()[0, 0])
            raise ValueError(f"scene {b}: ground_z {self.ground_z[b].item():g} is not below ceiling_z "
                             f"{self.ceiling_z[b].item():g} (no room to fly)")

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
    def device(self) -> torch.device:
        return self.spheres.device

    @property
    def has_motion(self) -> bool:
        """True if any sphere or vertical cylinder has a non-zero velocity (computed once:
        scenes are immutable, and on a GPU the answer costs a synchronisation)."""
        cached = self.__dict__.get("_has_motion")
        if cached is None:
            cached = bool(self.sphere_velocities.any()) or bool(self.cylinder_velocities.any())
            object.__setattr__(self, "_has_motion", cached)
        return cached

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> Scene:
        """The scene in `dtype` and/or on `device` (itself when nothing changes); an
        environment moves its scene to its device once per episode (`QuadEnv.reset`)."""
        dtype = self.dtype if dtype is None else dtype
        device = self.device if device is None else torch.device(device)
        if dtype == self.dtype and device.type == self.device.type:
            return self
        moved = self.map_rows(lambda x: x.to(device=device, dtype=dtype))
        if "_has_motion" in self.__dict__:
            object.__setattr__(moved, "_has_motion", self.__dict__["_has_motion"])
        return moved

    def index(self, i: int) -> Scene:
        """Scene i of the batch, as a batch of one."""
        try:
            k = None if isinstance(i, bool) else operator.index(i)
        except TypeError:
            k = None
        if k is None or not -self.batch_size <= k < self.batch_size:
            raise IndexError(f"scene index {i!r} is not an integer in [0, {self.batch_size}) (the batch size)")
        i = k % self.batch_size
        return self.map_rows(lambda x: x[i:i + 1].clone())

    def repeat(self, batch_size: int) -> Scene:
        """A batch of one repeated `batch_size` times (so each copy can move on its own)."""
        if self.batch_size != 1:
            raise ValueError(f"repeat needs a scene batch of 1, got {self.batch_size}")
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
        return self.map_rows(lambda x: x.expand(batch_size, *x.shape[1:]).clone())

    def per_drone(self, batch_size: int) -> Scene:
        """The scene with one row per drone of a batch of `batch_size`: itself when it has
        that batch; a batch of one repeated; or, for a swarm, each group's scene repeated
        for its drones (a group's drones are consecutive rows, `batch_size /
        self.batch_size` of them)."""
        n = self.batch_size
        if n == batch_size:
            return self
        if n == 1:
            return self.repeat(batch_size)
        if batch_size % n:
            raise ValueError(f"a scene batch of {n} cannot serve {batch_size} drones (not a multiple)")
        return self.map_rows(lambda x: x.repeat_interleave(batch_size // n, dim=0))

    def map_rows(self, fn) -> Scene:
        """The scene with `fn` applied to each of its tensors (every field but the name,
        each with the scene batch as its leading axis; an absent start or goal stays None):
        the one way to slice, repeat or move a scene batch."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "name"}
        return dataclasses.replace(self, **{name: None if x is None else fn(x) for name, x in values.items()})

    # -- moving obstacles ----------------------------------------------------------------
    def advance(self, dt: TensorOrFloat, check_finite: bool = True) -> Scene:
        """The scene dt seconds later: sphere centres += sphere_velocities * dt, vertical
        cylinder axes += cylinder_velocities * dt. dt: a float or a [B] tensor.
        `check_finite=False` skips the NaN test, a read of the host (the environment's
        own time steps, finite by construction, on a GPU)."""
        dt = torch.as_tensor(dt, dtype=self.dtype, device=self.device)
        if dt.dim() == 0:
            dt = dt.expand(self.batch_size)
        if tuple(dt.shape) != (self.batch_size,):
            raise ValueError(f"dt must be a float or have shape [{self.batch_size}], got {list(dt.shape)}")
        if check_finite and not bool(torch.isfinite(dt).all()):
            raise ValueError("dt must be finite, got NaN or inf")
        dt = dt[:, None, None]
        spheres = self.spheres.clone()
        spheres[..., :3] += self.sphere_velocities * dt
        cylinders = self.cylinders.clone()
        cylinders[..., :2] += self.cylinder_velocities * dt
        moved = dataclasses.replace(self, spheres=spheres, cylinders=cylinders)
        if "_has_motion" in self.__dict__:  # the velocities are the same
            object.__setattr__(moved, "_has_motion", self.__dict__["_has_motion"])
        return moved

    # -- the packed form the kernels read -----------------------------------------------------
    def packed(self) -> torch.Tensor:
        """[B, 1 + N, PACK_WIDTH], contiguous, in the scene's dtype (cached: scenes are
        immutable). See PRIM_* for the row layout."""
        cached = self.__dict__.get("_packed")
        if cached is not None:
            return cached
        B, dtype, device = self.batch_size, self.dtype, self.device
        header = torch.zeros(B, 1, PACK_WIDTH, dtype=dtype, device=device)
        header[:, 0, HEADER_GROUND] = self.ground_z
        header[:, 0, HEADER_CEILING] = self.ceiling_z
        blocks = [header]
        for prim_type, rows in ((PRIM_SPHERE, self.spheres), (PRIM_CYLINDER, self.cylinders),
                                (PRIM_CYLINDER_H, self.cylinders_h), (PRIM_BOX, self.boxes)):
            n = rows.shape[1]
            block = torch.zeros(B, n, PACK_WIDTH, dtype=dtype, device=device)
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
                if not all(_finite_number(x) for x in row):
                    raise ValueError(f"scene key '{key}' row {i}: non-finite value or one beyond "
                                     f"+-{MAX_COORDINATE:g} in {row!r}")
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
                if not isinstance(x, (int, float)) or isinstance(x, bool) or not _finite_number(x):
                    raise ValueError(f"scene key '{key}' must be a finite number within "
                                     f"+-{MAX_COORDINATE:g}, got {x!r}")
                scalars[key] = float(x)
        points = {}
        for key in ("start", "goal"):
            if key in d:
                x = d[key]
                if (not isinstance(x, (list, tuple)) or len(x) != 3
                        or not all(isinstance(c, (int, float)) and not isinstance(c, bool)
                                   and _finite_number(c) for c in x)):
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
    looked up in the package's `scenes/` folder. A file that cannot be read or is not
    a valid scene (missing, a folder, too large, not UTF-8, not JSON, nested too deep,
    absurd numbers) raises ValueError naming the file."""
    if not isinstance(path, str) or not path:
        raise ValueError(f"scene file name must be a non-empty string, got {path!r}")
    if not os.path.exists(path):
        bundled = os.path.join(os.path.dirname(__file__), "scenes", path if path.endswith(".json") else path + ".json")
        if os.path.exists(bundled):
            path = bundled
    if not os.path.exists(path):
        raise ValueError(f"scene file {path}: does not exist")
    if os.path.isdir(path):
        raise ValueError(f"scene file {path}: is a folder, not a file")
    try:
        size = os.path.getsize(path)
        if size > MAX_SCENE_FILE_BYTES:
            raise ValueError(f"scene file {path}: {size} bytes, more than the {MAX_SCENE_FILE_BYTES} allowed")
        with open(path, "rb") as f:
            text = f.read().decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise ValueError(f"scene file {path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise ValueError(f"scene file {path}: cannot be read: {e.strerror or e}") from None
    try:
        d = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as e:
        raise ValueError(f"scene file {path}: not valid JSON: {e}") from None
    except RecursionError:
        raise ValueError(f"scene file {path}: nested too deeply to be a scene") from None
    except ValueError as e:  # NaN/Infinity literals, integers with too many digits
        raise ValueError(f"scene file {path}: {e}") from None
    try:
        return Scene.from_dict(d, dtype=dtype)
    except (ValueError, RecursionError, OverflowError) as e:
        raise ValueError(f"scene file {path}: {e}") from None


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a number a scene can hold")


def _finite_number(x) -> bool:
    """A real number (not bool) that is finite and within +-MAX_COORDINATE."""
    try:
        return math.isfinite(x) and abs(x) <= MAX_COORDINATE
    except OverflowError:  # an int too large for a float
        return False


def save_scene(scene: Scene, path: str, i: int = 0) -> None:
    with open(path, "w") as f:
        json.dump(scene.to_dict(i), f, indent=1)
