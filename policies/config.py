"""The experiment's config (`TrainConfig`: task, loss, optimiser, policy and run, read
by both trainers, the checkpoint and the evaluator) and its presets.

One home per number: every default lives in one field here or in `SimConfig`; the
trainer, the CLI and the checkpoints read it from there. The batch size is
`TrainConfig.batch_size`; the simulator's `sim.batch_size` always equals it.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from taichi_quad import SimConfig
from taichi_quad.detour import COMMIT_SPEED, DETOUR_AROUND
from taichi_quad.eval_scenes import WALLS_HALF_WIDTH, scene_family_names
from taichi_quad.options import Rule, check_config, option
from taichi_quad.swarm import DRONE_HEIGHT_RATIO, DRONE_RADIUS_RANGE, GROUP_SIZES, MAX_GROUP_SIZE

from .seeds import MAX_SEED  # the one bound (iteration seeds: seed * 1 000 003 + iteration)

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
VELOCITY_TARGETS = ("goal", "detour", "true-goal")
EXTRA_FAMILIES = tuple(name for name in scene_family_names() if name != "random")
"""Evaluation families a run may mix into its training scenes (`extra_family`)."""
SWAP_GATE_LARGEST = (4.0, 1.5)
"""The largest gate side (m) of the swap training scenes: at the curriculum's start, and
from its end on."""
SWAP_GATE_SMALLEST = 1.0
"""The smallest gate side (m) of the swap training scenes (the task's)."""
RETIRED_FIELDS = ("split_obstacle_loss", "obstacle_split_weights")
"""Fields of checkpoints written by taichi-quad 0.1.0 that no longer exist (ignored on load)."""
ADDED_FIELDS = {"detour_around": "blocker"}
"""Fields added since taichi-quad 0.2.0 whose default differs from what a config written
before them meant: a config without the field reads back with this value."""


def linear_schedule(start: float, end: float, iteration: int, iterations: int) -> float:
    """A curriculum's value at `iteration`: `start` at 0, linear to `end` at `iterations`,
    `end` from then on (and throughout when `iterations` is 0)."""
    if iterations == 0:
        return end
    return start + (end - start) * min(1.0, iteration / iterations)


@dataclass
class TrainConfig:
    """Training hyperparameters (paper Table S1 for the `paper` preset)."""
    iters: int = option(50_000, low=1, high=100_000_000)
    """Training iterations (AdamW steps); the learning rate decays over them."""
    batch_size: int = option(64, low=1, high=1 << 20)
    """B, environments per iteration (the simulator's batch size follows it)."""
    horizon: int = option(150, low=2, high=100_000)
    """N, time steps per rollout."""
    lr: float = option(1e-3, low=0, low_open=True, high=10)
    """AdamW learning rate (Table S1: 1e-3)."""
    lr_final_fraction: float = option(0.01, low=0, high=1)
    """Cosine decay of the learning rate to this fraction of `lr` (published code: 1%)."""
    weight_decay: float = option(0.01, low=0, high=1)
    """AdamW weight decay (Table S1: 0.01)."""
    grad_clip: float = option(0.0, low=0, high=1e4)
    """Clip the gradient norm to this value; 0 = off (paper)."""
    seed: int = option(0, low=0, high=MAX_SEED)
    """Seed of everything a run draws (scenes, dynamics, noise, initial weights)."""
    speed_multiplier: float = option(1.0, low=0, low_open=True, high=20)
    """The episode's maximum speed is drawn in [0.75, 3.25] x this (m/s)."""
    gate_probability: float = option(0.0, low=0, high=1)
    """Probability that an iteration's scenes each get a gate wall (`random_scenes(gates=True)`:
    a wall across the corridor with a square opening); 0 = the published default."""
    extra_family: str = option("", choices=("", *EXTRA_FAMILIES))
    """An evaluation scene family (urban, forest, dynamic or gate; `taichi_quad.eval_scenes`)
    that some iterations fly instead of the training distribution; "" = none (published)."""
    extra_family_probability: float = option(0.0, low=0, high=1)
    """Probability that an iteration's scenes are all `extra_family`'s (drawn at the
    iteration's speeds; gate walls, ground voxels and scene yaw do not apply to them)."""
    extra_family_2: str = option("", choices=("", *EXTRA_FAMILIES))
    """A second evaluation family mixed in the same way (e.g. urban and dynamic in one
    run); "" = none."""
    extra_family_2_probability: float = option(0.0, low=0, high=1)
    """Probability that an iteration that does not fly `extra_family` flies
    `extra_family_2` (so its share of all iterations is (1 - P1) x P2)."""
    extra_family_3: str = option("", choices=("", *EXTRA_FAMILIES))
    """A third evaluation family mixed in the same way (e.g. walls beside urban and
    dynamic); "" = none."""
    extra_family_3_probability: float = option(0.0, low=0, high=1)
    """Probability that an iteration that flies neither `extra_family` nor
    `extra_family_2` flies `extra_family_3`."""
    wall_curriculum_iters: int = option(0, low=0, high=100_000_000)
    """A curriculum of walls (ours): the largest half-width of the `walls` family's walls
    grows linearly from 1 m (a sideways step clears it) at iteration 0 to 10 m (20 m
    across, far wider than the view) at this iteration and stays there; 0 = every width
    from the first iteration. Needs `walls` among the extra families."""
    margin_min: float = option(0.1, low=0, low_open=True, high=10, unit="m")
    """Lower end of r_q, the drone's radius/margin in the avoidance loss, drawn from U(min, max) (m)."""
    margin_max: float = option(0.3, low=0, low_open=True, high=10, unit="m")
    """Upper end of r_q, the drone's radius/margin in the avoidance loss (m)."""
    collision_radius: float = option(0.15, low=0, low_open=True, high=10, unit="m")
    """An environment counts as collided when its centre comes closer than this."""
    substeps: int = option(10, low=1, high=1000)
    """S, obstacle-distance samples per step (published code: 10)."""
    use_velocity: bool = True
    """False: the odometry-free variant (no velocity input; velocity-estimate loss)."""
    first_stride: int = option(2, low=1, high=8)
    """Stride of the first convolution (published code 2; the paper states 1)."""
    obstacle_loss: str = option("paper", choices=OBSTACLE_LOSSES)
    """Form of the avoidance term: "paper" (v_c (relu(1 - c)^2 + beta_1 softplus(-beta_2 c))
    at the S points p + v tau, tau in [0, dt], each with its own v_c, weight lambda_c);
    "code" (the same samples, v_c clamped below at 1, clearance and collision terms
    with their own weights loss_clearance, loss_collision); "chord" (one distance per
    step, the minimum over S points of the flown segment, one v_c per step)."""
    approach_speed_min: float = option(0.0, low=0, high=100, unit="m/s")
    """Lower clamp of v_c in the "paper" and "chord" forms (paper 0: a drone that stops
    or moves away gets no penalty); the "code" form clamps at 1."""
    velocity_window: str = option("forward", choices=VELOCITY_WINDOWS)
    """The 2 s velocity average: "forward" (the next 30 steps, published code; T - 30
    terms) or "trailing" (the last 30 steps)."""
    velocity_target: str = option("goal", choices=VELOCITY_TARGETS)
    """The velocity loss's target: "goal" (v_set, what the policy is given: the paper),
    "detour" (ours): where a wall, building or trunk blocks the straight line within
    `detour_lookahead`, v_set bent towards its nearer edge, or towards the side the drone
    already slides to (`taichi_quad.detour`); computed from the scene, never fed to the
    policy, which still sees v_set; or "true-goal" (ours, for odometry-free runs):
    goal - p_k from the true position, while the policy sees its frozen (and drifting)
    target, so that a drone that dodged or drifted off the start-goal line is asked to
    come back to it (the same as "goal" for a policy that sees its position)."""
    detour_lookahead: float = option(6.0, low=0, low_open=True, high=100, unit="m")
    """Obstacles further than this (m) along the line to the goal do not bend the "detour" target."""
    detour_clearance: float = option(0.5, low=0, high=10, unit="m")
    """The "detour" target aims this far (m) outside the blocking obstacle's edge."""
    detour_commit_speed: float = option(COMMIT_SPEED, low=0, high=100, unit="m/s")
    """A drone sliding sideways (across the line to the goal) faster than this keeps the
    "detour" target on that side; slower, the side is the edge needing the smaller turn
    (which a policy facing a wall wider than its view cannot see)."""
    detour_blind_side: str = option("nearer", choices=("nearer", "left"))
    """Where neither edge of the blocker is in the camera's view (both turn further than
    its horizontal half-angle from the line to the goal) and the drone is not sliding:
    "nearer" (the edge needing the smaller turn, which the policy cannot see) or "left"
    (a fixed side it can learn to take)."""
    detour_around: str = option("cluster", choices=DETOUR_AROUND)
    """What the "detour" target goes around: "cluster" (the blocker and every footprint in
    the way to its edge, so buildings side by side are passed as one) or "blocker" (the
    first blocker alone; `single_agent_detour`'s first two stages were trained with it)."""
    smoothness_on: str = option("command", choices=SMOOTHNESS_TARGETS)
    """The acceleration and jerk penalties act on the "command" (commanded net
    acceleration, published code) or on the simulated "acceleration"."""
    depth_timing: str = option("previous", choices=DEPTH_TIMINGS)
    """"previous": the depth image is one control step older than the state (published
    code); "same": both from the same state."""
    damped_command: bool = True
    """The command is a_pred - v_pred (published code: the velocity estimate damps it);
    False: a_pred alone."""
    yaw_drift: bool = False
    """The target vector is frozen at its first value and turned every step by a
    per-episode drift rate: the policy never sees its position (published odometry-free
    and single-agent configs)."""
    yaw_drift_deg_per_s: float = option(5.0, low=0, high=90, unit="deg/s")
    """Std of the per-episode drift rate (deg/s)."""
    explore_push_std: float = option(0.0, low=0, high=100, unit="m/s^2")
    """Exploration in BPTT (ours): the std (m/s^2) per horizontal world axis of a push
    added to each episode's command for `explore_push_steps` steps from a step drawn
    uniformly in the horizon, so that some rollouts leave a hover the policy would keep
    and the gradient can prefer them; an external force (no gradient, not in the
    smoothness terms). 0: off (the draws of a run without it are unchanged)."""
    explore_push_steps: int = option(15, low=1, high=100_000)
    """How many control steps a push lasts (15: one second)."""
    scene_distribution: str = option("code", choices=SCENE_DISTRIBUTIONS)
    """`random_scenes` distribution: "code" (published) or "legacy" (denser, one direction)."""
    ground_voxels: bool = False
    """Training scenes get 2 half-buried huge spheres and 10 flat ground boxes."""
    scene_yaw_rotation: bool = False
    """Training scenes and start/goal turned by a random yaw in [-0.75, 0.75] rad."""
    scaffold: bool = False
    """Half of the iterations' scenes get a scaffold of thin bars."""
    ground_bumps: int = option(0, low=0, high=100)
    """Half-buried spheres on the ground per training scene (legacy distribution)."""
    group_sizes: tuple = option((1, 1), low=1, high=MAX_GROUP_SIZE)
    """G, drones per swarm group (consecutive environments that share one scene and see
    each other, taichi_quad/swarm.py), drawn per iteration with equal probability from
    this pair; each must divide batch_size. (1, 1): single agent; published swarm (4, 8)."""
    drone_radius_range: tuple = option(DRONE_RADIUS_RANGE, low=0, low_open=True, high=1, unit="m")
    """r (m) of the spheroid a drone of the group is to the others, drawn per iteration
    from U(low, high) (published code U(0.1, 0.15))."""
    drone_height_ratio: float = option(DRONE_HEIGHT_RATIO, low=0, low_open=True, high=1)
    """The drone spheroid's vertical semi-axis over r (published code 1/2: the quadric
    x^2 + y^2 + 4 z^2 = r^2)."""
    swarm_gradient: str = option("own", choices=SWARM_GRADIENTS)
    """Which drone the distance to another drone of the group is differentiated for:
    "own" (the drone's own position; the other is held fixed, as in the published code)
    or "both" (the exact derivative: the avoidance loss pushes both drones apart)."""
    swap_probability: float = option(0.0, low=0, high=1)
    """Share of a swarm run's iterations (ours) in which every group flies the swap task's
    scene instead of the training distribution (`policies.evaluation.swarm.swap_task`: a
    wall with one square gate, G / 2 drones a side 1.5 m apart, each to the start of the
    drone facing it; the gate side ~ U(1, s) m, `swap_gate_side`); 0 = off (published)."""
    swap_curriculum_iters: int = option(0, low=0, high=100_000_000)
    """A curriculum of gates for the swap scenes: s narrows linearly from 4 m (the
    opening spans the lines of all but a group of 8's outer drones) at iteration 0 to 1.5 m (the training gates'
    largest) at this iteration; 0 = s = 1.5 m from the first iteration."""
    swarm_forest_probability: float = option(0.0, low=0, high=1)
    """Share of a swarm run's iterations (ours) in which every group flies the
    swarm-forest task's scene instead of the training distribution
    (`policies.evaluation.swarm.swarm_forest_task`: a `forest` family scene, the G drones
    abreast 1 m apart, each to its own goal; one maximum speed per group drawn as in
    training); with `swap_probability`, the two shares add up to at most 1; 0 = off (published)."""
    loss_velocity: float = option(1.0, low=0, high=1e6)
    """lambda_v, weight of the velocity-tracking term."""
    loss_obstacle: float = option(2.0, low=0, high=1e6)
    """lambda_c, weight of the "paper"/"chord" avoidance term (its barrier has beta_1 = 2.5)."""
    loss_clearance: float = option(1.5, low=0, high=1e6)
    """Weight of the "code" form's clearance term mean(v_c relu(1 - c)^2)."""
    loss_collision: float = option(2.0, low=0, high=1e6)
    """Weight of the "code" form's collision term mean(v_c softplus(-32 c))."""
    loss_acceleration: float = option(0.01, low=0, high=1e6)
    """lambda_a, weight of the acceleration penalty."""
    loss_jerk: float = option(0.001, low=0, high=1e6)
    """lambda_j, weight of the jerk penalty."""
    loss_velocity_estimate: float = option(2.0, low=0, high=1e6)
    """Weight of the velocity-estimate MSE against the true velocity (published code: 2,
    with odometry and without)."""
    loss_ground_affinity: float = option(0.0, low=0, high=1e6)
    """Weight of the published code's ground-affinity term mean(relu(z)^2), a pull below
    z = 0 (1 m above the ground plane at z = -1). A `+` typo in the code adds it at weight
    1 to every published run; 0 leaves it out (README, "Differences")."""
    batched_stem: bool = True
    """Replay the CNN stem on the T*B stored inputs, in chunks, in the backward pass
    (same gradients as per-step autograd, less memory)."""
    checkpoint_every_s: float = option(120.0, low=0, high=1e9, unit="s")
    """Write the checkpoint at least every this many seconds of wall time."""
    figure_every: int = option(0, low=0, high=100_000_000)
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
        d = {**ADDED_FIELDS, **d}
        for name in ("group_sizes", "drone_radius_range"):  # JSON gives lists
            if isinstance(d.get(name), list):
                d[name] = tuple(d[name])
        return cls(**d)

    def mixed_families(self) -> tuple[tuple[str, float], ...]:
        """(family, probability) of each evaluation family the run mixes into its training
        scenes (`extra_family`, then `extra_family_2`, then `extra_family_3`), in the order
        they are drawn."""
        return tuple((family, probability) for family, probability in (
            (self.extra_family, self.extra_family_probability),
            (self.extra_family_2, self.extra_family_2_probability),
            (self.extra_family_3, self.extra_family_3_probability)) if family)

    def swap_gate_side(self, iteration: int) -> float:
        """The largest gate side s (m) of the swap scenes at `iteration` (`swap_curriculum_iters`)."""
        return linear_schedule(*SWAP_GATE_LARGEST, iteration, self.swap_curriculum_iters)

    def wall_half_width(self, iteration: int) -> tuple[float, float]:
        """(low, high): the half-widths (m) the `walls` family's walls are drawn in at
        `iteration` (`wall_curriculum_iters`)."""
        low, high = WALLS_HALF_WIDTH
        return low, linear_schedule(low, high, iteration, self.wall_curriculum_iters)

    def validate(self, sync: bool = False) -> None:
        """ConfigError (a ValueError) naming the first invalid field: every field's type,
        declared range or choices, then `TRAIN_RULES`, then the simulator's. `sync`
        (construction) first makes `sim.batch_size` follow `batch_size`; otherwise they
        must agree."""
        if sync and isinstance(self.sim, SimConfig) and self.sim.batch_size != self.batch_size:
            check_config(self)  # the batch size itself first
            self.sim = self.sim.replace(batch_size=self.batch_size)
        check_config(self)
        self.sim.validate()
        check_config(self, TRAIN_RULES)


POLICY_POOL = 4
"""taichi_quad.render.POLICY_POOL: the policy sees the depth image max-pooled 4 x 4."""


def _stem_fits(size: int, first_stride: int) -> bool:
    """The policy's stem needs a pooled image of >= 2 cells and >= 5 cells after its first convolution."""
    return size // POLICY_POOL >= 2 and (size // POLICY_POOL - 2) // first_stride + 1 >= 5


def _stem_rule(name: str) -> Rule:
    return Rule(name, lambda c: getattr(c.sim, name) % POLICY_POOL == 0 and _stem_fits(getattr(c.sim, name),
                                                                                        c.first_stride),
                lambda c: (f"the policy needs a multiple of {POLICY_POOL}" if getattr(c.sim, name) % POLICY_POOL
                           else f"too small for the policy's stem with first_stride {c.first_stride} (needs >= "
                                f"{POLICY_POOL * (4 * c.first_stride + 2)})"), owner="SimConfig")


def _extra_family_rules(name: str) -> tuple[Rule, Rule]:
    """An extra family's probability needs the family; the family needs groups of 1."""
    return (Rule(f"{name}_probability", lambda c: getattr(c, f"{name}_probability") == 0 or bool(getattr(c, name)),
                 f"needs {name}"),
            Rule(name, lambda c: not getattr(c, name) or all(size == 1 for size in c.group_sizes),
                 "the evaluation families have no swarm scenes; needs groups of 1"))


TRAIN_RULES = (
    Rule("batch_size", lambda c: c.sim.batch_size == c.batch_size,
         lambda c: f"sim.batch_size = {c.sim.batch_size} must equal it"),
    *(rule for name in ("extra_family", "extra_family_2", "extra_family_3") for rule in _extra_family_rules(name)),
    Rule("swap_probability", lambda c: c.swap_probability == 0
         or all(size >= 2 and size % 2 == 0 for size in c.group_sizes),
         "a swap needs even groups of >= 2 drones (group_sizes)"),
    Rule("swarm_forest_probability", lambda c: c.swarm_forest_probability == 0
         or all(size >= 2 for size in c.group_sizes), "swarm forests need groups of >= 2 drones (group_sizes)"),
    Rule("swarm_forest_probability", lambda c: c.swarm_forest_probability + c.swap_probability <= 1,
         "swarm_forest_probability + swap_probability must be <= 1"),
    Rule("swap_curriculum_iters", lambda c: c.swap_curriculum_iters == 0 or c.swap_probability > 0,
         "needs swap_probability > 0"),
    Rule("wall_curriculum_iters", lambda c: c.wall_curriculum_iters == 0
         or "walls" in (family for family, _ in c.mixed_families()), "needs walls among the extra families"),
    Rule("margin_min", lambda c: c.margin_min <= c.margin_max, "need 0 < margin_min <= margin_max"),
    Rule("group_sizes", lambda c: all(c.batch_size % size == 0 for size in c.group_sizes),
         lambda c: f"each must divide batch_size = {c.batch_size}"),
    Rule("drone_radius_range", lambda c: c.drone_radius_range[0] <= c.drone_radius_range[1],
         "need 0 < low <= high <= 1 m"),
    Rule("scene_distribution", lambda c: c.scene_distribution != "legacy" or not (c.ground_voxels or c.scaffold),
         "ground_voxels and scaffold need the code distribution"),
    _stem_rule("depth_height"),
    _stem_rule("depth_width"),
)
"""The checks that couple `TrainConfig`'s fields to each other and to its simulator's
(each field's own range is in its declaration)."""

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
