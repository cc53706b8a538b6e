"""The BPTT trainer's hyperparameters (`TrainConfig`) and its presets.

One home per number: every default lives in one field here or in `SimConfig`; the
trainer, the CLI and the checkpoints read it from there. The batch size is
`TrainConfig.batch_size`; the simulator's `sim.batch_size` always equals it.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from taichi_quad import SimConfig
from taichi_quad.eval_scenes import scene_family_names
from taichi_quad.swarm import DRONE_HEIGHT_RATIO, DRONE_RADIUS_RANGE, GROUP_SIZES, MAX_GROUP_SIZE

from ..seeds import MAX_SEED  # noqa: F401 - the one bound (iteration seeds: seed * 1 000 003 + iteration)

LOSS_TERMS = ("loss_velocity", "loss_obstacle", "loss_clearance", "loss_collision", "loss_acceleration",
              "loss_jerk", "loss_velocity_estimate", "loss_ground_affinity")
"""The weighted terms of the objective: each is also the TrainConfig field of its weight."""
OBSTACLE_LOSSES = ("paper", "code", "chord")
"""Forms of the obstacle-avoidance term (see `policies.bptt.losses.loss_terms`)."""
VELOCITY_WINDOWS = ("forward", "trailing")
SMOOTHNESS_TARGETS = ("command", "acceleration")
DEPTH_TIMINGS = ("previous", "same")
SCENE_DISTRIBUTIONS = ("code", "legacy")
SWARM_GRADIENTS = ("own", "both")
VELOCITY_TARGETS = ("goal", "detour")
EXTRA_FAMILIES = tuple(name for name in scene_family_names() if name != "random")
"""Evaluation families a run may mix into its training scenes (`extra_family`)."""
RETIRED_FIELDS = ("split_obstacle_loss", "obstacle_split_weights")
"""Fields of checkpoints written by taichi-quad 0.1.0 that no longer exist (ignored on load)."""


@dataclass
class TrainConfig:
    """Training hyperparameters (paper Table S1 for the `paper` preset)."""
    iters: int = 50_000
    """Training iterations (AdamW steps); the learning rate decays over them."""
    batch_size: int = 64
    """B, environments per iteration (the simulator's batch size follows it)."""
    horizon: int = 150
    """N, time steps per rollout."""
    lr: float = 1e-3
    """AdamW learning rate (Table S1: 1e-3)."""
    lr_final_fraction: float = 0.01
    """Cosine decay of the learning rate to this fraction of `lr` (published code: 1%)."""
    weight_decay: float = 0.01
    """AdamW weight decay (Table S1: 0.01)."""
    grad_clip: float = 0.0
    """Clip the gradient norm to this value; 0 = off (paper)."""
    seed: int = 0
    """Seed of everything a run draws (scenes, dynamics, noise, initial weights)."""
    speed_multiplier: float = 1.0
    """The episode's maximum speed is drawn in [0.75, 3.25] x this (m/s)."""
    gate_probability: float = 0.0
    """Probability that an iteration's scenes each get a gate wall (`random_scenes(gates=True)`:
    a wall across the corridor with a square opening); 0 = the published default."""
    extra_family: str = ""
    """An evaluation scene family (urban, forest, dynamic or gate; `taichi_quad.eval_scenes`)
    that some iterations fly instead of the training distribution; "" = none (published)."""
    extra_family_probability: float = 0.0
    """Probability that an iteration's scenes are all `extra_family`'s (drawn at the
    iteration's speeds; gate walls, ground voxels and scene yaw do not apply to them)."""
    margin_min: float = 0.1
    """Lower end of r_q, the drone's radius/margin in the avoidance loss, drawn from U(min, max) (m)."""
    margin_max: float = 0.3
    """Upper end of r_q, the drone's radius/margin in the avoidance loss (m)."""
    collision_radius: float = 0.15
    """An environment counts as collided when its centre comes closer than this."""
    substeps: int = 10
    """S, obstacle-distance samples per step (published code: 10)."""
    use_velocity: bool = True
    """False: the odometry-free variant (no velocity input; velocity-estimate loss)."""
    first_stride: int = 2
    """Stride of the first convolution (published code 2; the paper states 1)."""
    obstacle_loss: str = "paper"
    """Form of the avoidance term: "paper" (v_c (relu(1 - c)^2 + beta_1 softplus(-beta_2 c))
    at the S points p + v tau, tau in [0, dt], each with its own v_c, weight lambda_c);
    "code" (the same samples, v_c clamped below at 1, clearance and collision terms
    with their own weights loss_clearance, loss_collision); "chord" (one distance per
    step, the minimum over S points of the flown segment, one v_c per step)."""
    approach_speed_min: float = 0.0
    """Lower clamp of v_c in the "paper" and "chord" forms (paper 0: a drone that stops
    or moves away gets no penalty); the "code" form clamps at 1."""
    velocity_window: str = "forward"
    """The 2 s velocity average: "forward" (the next 30 steps, published code; T - 30
    terms) or "trailing" (the last 30 steps)."""
    velocity_target: str = "goal"
    """The velocity loss's target: "goal" (v_set, what the policy is given: the paper) or
    "detour" (ours): where a wall, building or trunk blocks the straight line within
    `detour_lookahead`, v_set bent towards its nearer edge, or towards the side the drone
    already slides to (`taichi_quad.detour`); computed from the scene, never fed to the
    policy, which still sees v_set."""
    detour_lookahead: float = 6.0
    """Obstacles further than this (m) along the line to the goal do not bend the "detour" target."""
    detour_clearance: float = 0.5
    """The "detour" target aims this far (m) outside the blocking obstacle's edge."""
    smoothness_on: str = "command"
    """The acceleration and jerk penalties act on the "command" (commanded net
    acceleration, published code) or on the simulated "acceleration"."""
    depth_timing: str = "previous"
    """"previous": the depth image is one control step older than the state (published
    code); "same": both from the same state."""
    damped_command: bool = True
    """The command is a_pred - v_pred (published code: the velocity estimate damps it);
    False: a_pred alone."""
    yaw_drift: bool = False
    """The target vector is frozen at its first value and turned every step by a
    per-episode drift rate: the policy never sees its position (published odometry-free
    and single-agent configs)."""
    yaw_drift_deg_per_s: float = 5.0
    """Std of the per-episode drift rate (deg/s)."""
    scene_distribution: str = "code"
    """`random_scenes` distribution: "code" (published) or "legacy" (denser, one direction)."""
    ground_voxels: bool = False
    """Training scenes get 2 half-buried huge spheres and 10 flat ground boxes."""
    scene_yaw_rotation: bool = False
    """Training scenes and start/goal turned by a random yaw in [-0.75, 0.75] rad."""
    scaffold: bool = False
    """Half of the iterations' scenes get a scaffold of thin bars."""
    ground_bumps: int = 0
    """Half-buried spheres on the ground per training scene (legacy distribution)."""
    group_sizes: tuple = (1, 1)
    """G, drones per swarm group (consecutive environments that share one scene and see
    each other, taichi_quad/swarm.py), drawn per iteration with equal probability from
    this pair; each must divide batch_size. (1, 1): single agent; published swarm (4, 8)."""
    drone_radius_range: tuple = DRONE_RADIUS_RANGE
    """r (m) of the spheroid a drone of the group is to the others, drawn per iteration
    from U(low, high) (published code U(0.1, 0.15))."""
    drone_height_ratio: float = DRONE_HEIGHT_RATIO
    """The drone spheroid's vertical semi-axis over r (published code 1/2: the quadric
    x^2 + y^2 + 4 z^2 = r^2)."""
    swarm_gradient: str = "own"
    """Which drone the distance to another drone of the group is differentiated for:
    "own" (the drone's own position; the other is held fixed, as in the published code)
    or "both" (the exact derivative: the avoidance loss pushes both drones apart)."""
    loss_velocity: float = 1.0
    """lambda_v, weight of the velocity-tracking term."""
    loss_obstacle: float = 2.0
    """lambda_c, weight of the "paper"/"chord" avoidance term (its barrier has beta_1 = 2.5)."""
    loss_clearance: float = 1.5
    """Weight of the "code" form's clearance term mean(v_c relu(1 - c)^2)."""
    loss_collision: float = 2.0
    """Weight of the "code" form's collision term mean(v_c softplus(-32 c))."""
    loss_acceleration: float = 0.01
    """lambda_a, weight of the acceleration penalty."""
    loss_jerk: float = 0.001
    """lambda_j, weight of the jerk penalty."""
    loss_velocity_estimate: float = 2.0
    """Weight of the velocity-estimate MSE against the true velocity (published code: 2,
    with odometry and without)."""
    loss_ground_affinity: float = 0.0
    """Weight of the published code's ground-affinity term mean(relu(z)^2), a pull below
    z = 0 (1 m above the ground plane at z = -1). A `+` typo in the code adds it at weight
    1 to every published run; 0 leaves it out (README, "Differences")."""
    batched_stem: bool = True
    """Replay the CNN stem on the T*B stored inputs, in chunks, in the backward pass
    (same gradients as per-step autograd, less memory)."""
    checkpoint_every_s: float = 120.0
    """Write the checkpoint at least every this many seconds of wall time."""
    figure_every: int = 0
    """Write TensorBoard figures every this many iterations (0 = only at the end)."""
    init_from: str = ""
    """A checkpoint (file or shipped policy's name) whose policy weights a new run starts
    from, with a fresh optimiser and schedule at iteration 0 (the published code's
    `--resume`: a warm start, e.g. a swarm fine-tuned from the single-agent policy);
    "" = seeded random weights. Read when the run starts, not on resume. A policy with
    velocity input may start an odometry-free run (its velocity inputs are dropped)."""
    sim: SimConfig = field(default_factory=SimConfig)

    def __post_init__(self) -> None:
        self.validate(sync=True)

    def loss_weights(self) -> dict[str, float]:
        """{term name: weight} for every term of the objective; the obstacle form decides
        which avoidance terms carry weight."""
        weights = {name: getattr(self, name) for name in LOSS_TERMS}
        if self.obstacle_loss == "code":
            weights["loss_obstacle"] = 0.0
        else:
            weights["loss_clearance"] = weights["loss_collision"] = 0.0
        return weights

    def scene_options(self) -> dict:
        """The keyword arguments of `random_scenes` that draw this run's training scenes
        (all but `gates`, which `gate_probability` decides per draw): one definition for
        the BPTT trainer and the PPO baseline's environment."""
        options = {"distribution": self.scene_distribution, "yaw_rotation": self.scene_yaw_rotation,
                   "ground_bumps": self.ground_bumps}
        if self.scene_distribution == "code":
            options.update(ground_voxels=self.ground_voxels, scaffold=self.scaffold)
        return options

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["sim"] = self.sim.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = {k: v for k, v in d.items() if k not in RETIRED_FIELDS}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown TrainConfig fields: {sorted(unknown)}")
        d["sim"] = SimConfig.from_dict(d.get("sim", {}))
        for name in ("group_sizes", "drone_radius_range"):  # JSON gives lists
            if isinstance(d.get(name), list):
                d[name] = tuple(d[name])
        return cls(**d)

    def validate(self, sync: bool = False) -> None:
        """Raise ValueError naming the first invalid field (type and range of every
        field, then the simulator's). `sync` (construction) first makes `sim.batch_size`
        follow `batch_size`; otherwise they must agree."""
        def bad(name, why):
            return ValueError(f"TrainConfig.{name} = {getattr(self, name)!r}: {why}")
        from taichi_quad.config import type_error

        defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
        for name, default in defaults.items():
            if name == "sim":
                if not isinstance(self.sim, SimConfig):
                    raise bad("sim", "must be a SimConfig")
                continue
            why = type_error(getattr(self, name), default)
            if why:
                raise bad(name, why)
        for name in ("iters", "batch_size", "substeps", "first_stride"):
            if getattr(self, name) < 1:
                raise bad(name, "must be >= 1")
        limits = {"iters": 100_000_000, "batch_size": 1 << 20, "horizon": 100_000, "substeps": 1000,
                  "first_stride": 8}
        for name, high in limits.items():
            if getattr(self, name) > high:
                raise bad(name, f"must be <= {high}")
        if self.horizon < 2:
            raise bad("horizon", "must be >= 2 (the jerk term needs two steps)")
        if not 0 < self.lr <= 10:
            raise bad("lr", "must be > 0 and <= 10")
        if not 0 <= self.lr_final_fraction <= 1:
            raise bad("lr_final_fraction", "must be in [0, 1]")
        for name in ("weight_decay", "grad_clip", "approach_speed_min", "checkpoint_every_s"):
            if getattr(self, name) < 0:
                raise bad(name, "must be >= 0")
        if self.weight_decay > 1:
            raise bad("weight_decay", "must be in [0, 1]")
        if not 0 <= self.seed <= MAX_SEED:
            raise bad("seed", f"must be in [0, {MAX_SEED}]")
        if not 0 < self.speed_multiplier <= 20:
            raise bad("speed_multiplier", "must be > 0 and <= 20")
        if not 0 <= self.gate_probability <= 1:
            raise bad("gate_probability", "must be a probability in [0, 1]")
        if not 0 <= self.extra_family_probability <= 1:
            raise bad("extra_family_probability", "must be a probability in [0, 1]")
        if self.extra_family not in ("", *EXTRA_FAMILIES):
            raise bad("extra_family", f"must be one of {', '.join(EXTRA_FAMILIES)} (or empty)")
        if self.extra_family_probability > 0 and not self.extra_family:
            raise bad("extra_family_probability", "needs extra_family")
        if self.extra_family and any(size != 1 for size in self.group_sizes):
            raise bad("extra_family", "the evaluation families have no swarm scenes; needs groups of 1")
        if not 0 < self.margin_min <= self.margin_max:
            raise bad("margin_min", "need 0 < margin_min <= margin_max")
        if self.margin_max > 10:
            raise bad("margin_max", "must be <= 10 m")
        if not 0 < self.collision_radius <= 10:
            raise bad("collision_radius", "must be > 0 and <= 10 m")
        if self.approach_speed_min > 100:
            raise bad("approach_speed_min", "must be <= 100 m/s")
        for name, allowed in (("obstacle_loss", OBSTACLE_LOSSES), ("velocity_window", VELOCITY_WINDOWS),
                              ("smoothness_on", SMOOTHNESS_TARGETS), ("depth_timing", DEPTH_TIMINGS),
                              ("scene_distribution", SCENE_DISTRIBUTIONS), ("swarm_gradient", SWARM_GRADIENTS),
                              ("velocity_target", VELOCITY_TARGETS)):
            if getattr(self, name) not in allowed:
                raise bad(name, f"must be one of {', '.join(allowed)}")
        if not 0 < self.detour_lookahead <= 100:
            raise bad("detour_lookahead", "must be > 0 and <= 100 m")
        if not 0 <= self.detour_clearance <= 10:
            raise bad("detour_clearance", "must be in [0, 10] m")
        if not 0 <= self.yaw_drift_deg_per_s <= 90:
            raise bad("yaw_drift_deg_per_s", "must be in [0, 90] deg/s")
        if not 0 <= self.ground_bumps <= 100:
            raise bad("ground_bumps", "must be in [0, 100]")
        for size in self.group_sizes:
            if isinstance(size, float) or not 1 <= size <= MAX_GROUP_SIZE:
                raise bad("group_sizes", f"must hold integers in [1, {MAX_GROUP_SIZE}]")
            if self.batch_size % size:
                raise bad("group_sizes", f"each must divide batch_size = {self.batch_size}")
        if not 0 < self.drone_radius_range[0] <= self.drone_radius_range[1] <= 1:
            raise bad("drone_radius_range", "need 0 < low <= high <= 1 m")
        if not 0 < self.drone_height_ratio <= 1:
            raise bad("drone_height_ratio", "must be in (0, 1]")
        if self.scene_distribution == "legacy" and (self.ground_voxels or self.scaffold):
            raise bad("scene_distribution", "ground_voxels and scaffold need the code distribution")
        for name in defaults:
            if name.startswith("loss_") and getattr(self, name) < 0:
                raise bad(name, "a loss weight must be >= 0")
        if self.figure_every < 0:
            raise bad("figure_every", "must be >= 0 (0 = only at the end)")
        if sync and self.sim.batch_size != self.batch_size:
            self.sim = self.sim.replace(batch_size=self.batch_size)
        self.sim.validate()
        if self.sim.batch_size != self.batch_size:
            raise bad("batch_size", f"sim.batch_size = {self.sim.batch_size} must equal it")
        pool = 4  # taichi_quad.render.POLICY_POOL: the depth image is max-pooled 4 x 4
        for name in ("depth_height", "depth_width"):
            size = getattr(self.sim, name)
            if size % pool:
                raise ValueError(f"SimConfig.{name} = {size}: the policy needs a multiple of {pool}")
            cells = (size // pool - 2) // self.first_stride + 1
            if size // pool < 2 or cells < 5:
                raise ValueError(f"SimConfig.{name} = {size}: too small for the policy's stem with "
                                 f"first_stride {self.first_stride} (needs >= {pool * (4 * self.first_stride + 2)})")

PRESETS = {
    "paper": "Table S1 with the published code's defaults: B 64, 150 steps, 50 000 iterations, "
             "AdamW lr 1e-3 cosine to 1%, alpha 0.92, camera pitch 10 deg",
    "single-agent": "the published single_agent.args: speed multiplier 4, camera pitch 20 deg, ground "
                    "voxels, random scene yaw, yaw drift, code-form avoidance with clearance 3.0, collision 7.5",
    "quick": "a CPU-sized run that learns visibly in minutes: B 32, 90 steps, 300 iterations, lr 2e-3",
    "odometry-free": "single-agent without the velocity input (the published single_agent.args with --no_odom): "
                     "yaw drift, so no position either; velocity-estimate MSE at weight 2",
    "bptt": "paper without gradient decay (alpha = 0): the paper's ablation",
    "tiny": "seconds, for tests: B 4, 12 steps, 4 iterations",
    "swarm": "the published multi_agent.args: groups of 4 or 8 drones per scene (drawn per iteration) that "
             "see each other, gates on, B 256, 180 steps, fov tan 0.82, code-form avoidance with clearance 2.0, "
             "collision 5.0",
    "swarm-cpu": "swarm sized for 2 CPU cores: B 32 in groups of 4 or 8, the published 180 steps (at 90 few "
                 "episodes reach the gate), 3000 iterations",
}
"""Preset name -> what it sets (shown by `taichi-quad train --help`)."""


def preset(name: str) -> TrainConfig:
    """The TrainConfig of a preset in `PRESETS`."""
    if name == "paper":
        return TrainConfig()
    if name in ("single-agent", "odometry-free"):
        return TrainConfig(speed_multiplier=4.0, ground_voxels=True, scene_yaw_rotation=True, yaw_drift=True,
                           obstacle_loss="code", loss_clearance=3.0, loss_collision=7.5,
                           use_velocity=name == "single-agent",
                           sim=SimConfig(camera_pitch_deg=20.0, camera_fov_x_half_tan=0.82))
    if name == "bptt":
        return TrainConfig(sim=SimConfig(decay_alpha=0.0))
    if name == "quick":
        return TrainConfig(iters=300, batch_size=32, horizon=90, lr=2e-3)
    if name == "tiny":
        return TrainConfig(iters=4, batch_size=4, horizon=12, substeps=2)
    if name in ("swarm", "swarm-cpu"):
        size = {"batch_size": 256, "horizon": 180} if name == "swarm" else {"batch_size": 32, "horizon": 180,
                                                                              "iters": 3000}
        return TrainConfig(**size, group_sizes=GROUP_SIZES, gate_probability=1.0, obstacle_loss="code",
                           loss_clearance=2.0, loss_collision=5.0, sim=SimConfig(camera_fov_x_half_tan=0.82))
    raise ValueError(f"unknown preset {name!r}; known presets: {', '.join(PRESETS)}")
