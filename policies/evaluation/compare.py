"""`taichi-quad compare`: BPTT with gradient decay, plain BPTT (alpha = 0) and PPO on the
same simulator, the same seeds and the same budget of simulated environment steps (paper
Fig. 6E).

Every method flies B = `TrainConfig.batch_size` environments for N = `TrainConfig.horizon`
steps per iteration (B N samples: one BPTT rollout, one PPO rollout), so the budget buys
each the same number of iterations. Every `eval_every` samples (and before the first
iteration) the policy flies the same held-out `random` scenes (`policies.evaluation`:
success = the goal reached without collision) at one target speed. `compare.json`:
    {"curves": {method: [[samples, success_rate, avg_speed], ...]},
     "samples_to_reach_ppo_best": {method: samples or null}}
where a method reaches PPO's best when its success rate first is at least PPO's highest
(avg_speed: mean speed of the successful episodes, null if none succeeded);
`"samples_to_reach_success"`: {level: {method: samples or null}} for SUCCESS_LEVELS; and
`"ppo_reward_plateau"` (`reward_plateau` of PPO's training reward, from 20 iterations on)
says whether PPO's curve has flattened within the budget.
"""
from __future__ import annotations

import json
import math
import os
import signal
import time

import torch

from taichi_quad import device as tq_device
from taichi_quad import scene_family

from ..bptt.iteration import initial_policy, make_optimizer, train_iteration
from ..checkpoint import save_checkpoint
from ..config import TrainConfig
from ..device import use_device
from ..runfolder import RunLock, atomic_folder, atomic_write_text
from ..runloop import Checkpointer, MetricsLog, RunLoop, StopSignals, TrainingInterrupted, check_divergence
from ..seeds import HELD_OUT_SCENES, POLICY_WEIGHTS, derive_seed, derived_generator
from .evaluate import DEFAULT_SPEEDS, evaluate_batch, summarize
from .protocol import PROTOCOL

METHODS = ("bptt_decay", "bptt_no_decay", "ppo")
LABELS = {"bptt_decay": "BPTT with decay", "bptt_no_decay": "BPTT (alpha = 0)", "ppo": "PPO"}


def evaluate_policy(policy, cfg: TrainConfig, speed: float, episodes: int, seed: int) -> tuple[float, float | None]:
    """(success rate, avg speed of the successful episodes) on `episodes` held-out
    `random` scenes at target `speed`, the same scenes at every call."""
    held_out = derive_seed(HELD_OUT_SCENES, seed)   # training draws from other streams
    g = torch.Generator().manual_seed(held_out)
    scene, start, goal, _ = scene_family("random", episodes, g, max_speed=speed)
    policy.to(tq_device())  # in place (the BPTT policy is there already; PPO's exported actor moves)
    was_training = policy.training
    policy.eval()
    _, outcome, _ = evaluate_batch(policy, cfg, scene, start, goal, speed, held_out,
                                   drone_radius=cfg.collision_radius, goal_radius=PROTOCOL.goal_radius)
    policy.train(was_training)
    s = summarize(outcome)
    return s["success_rate"], s["avg_speed"]


PARTIAL_CURVE = "curve.partial.json"
"""A method's curve so far, {"setup", "curve", "wall_s"}, written at every evaluation:
with the method's checkpoint.pt it lets an interrupted comparison continue."""


class PartialCurve:
    """A method's evaluation points as they come, each written at once to PARTIAL_CURVE;
    `wall_s` adds this process's time to that of the runs it continues."""

    def __init__(self, folder: str, setup: dict, points: list | None = None, wall_before: float = 0.0):
        self.path, self.setup = os.path.join(folder, PARTIAL_CURVE), setup
        self.points, self.wall_before, self.t0 = list(points or []), wall_before, time.time()

    def wall_s(self) -> float:
        return self.wall_before + time.time() - self.t0

    def add(self, point: list) -> None:
        self.points.append(point)
        atomic_json(self.path, {"setup": self.setup, "curve": self.points, "wall_s": self.wall_s()})


def resume_point(folder: str, setup: dict, samples_per_iter: int, method: str) -> tuple[int, PartialCurve] | None:
    """(iteration, curve so far) from which an interrupted method continues: its
    checkpoint.pt and a partial curve of exactly `setup`; the curve keeps the points the
    checkpoint's policy had reached (BPTT evaluates before an iteration, so the point at
    the checkpoint's own iteration is evaluated again; PPO after one). None: start afresh."""
    from ..checkpoint import load_checkpoint

    saved = finished_curve(os.path.join(folder, PARTIAL_CURVE), setup)
    path = os.path.join(folder, "checkpoint.pt")
    if saved is None or not os.path.exists(path):
        return None
    try:
        payload = load_checkpoint(path)
    except ValueError:
        return None
    resumable = payload.get("trainer_state") if method == "ppo" else payload.get("optimizer")
    iteration = payload["iteration"]
    if not resumable or iteration < 1:
        return None
    reached = iteration * samples_per_iter
    keep = [p for p in saved["curve"] if (p[0] <= reached if method == "ppo" else p[0] < reached)]
    return iteration, PartialCurve(folder, setup, keep, float(saved.get("wall_s", 0.0)))


def run_bptt(cfg: TrainConfig, iters: int, eval_at, evaluate_fn, out_dir: str, progress=print,
             curve: PartialCurve | None = None, start: int = 0) -> list:
    """`iters` BPTT iterations of `cfg` (cosine schedule over them); evaluates before
    iteration i when `eval_at(i)` and after the last, adding each point to `curve`.
    Writes metrics.jsonl and checkpoint.pt (every `cfg.checkpoint_every_s`, on
    SIGINT/SIGTERM, then TrainingInterrupted, and the final policy, which `taichi-quad
    eval` flies) to `out_dir`. `start` > 0: continue from the checkpoint there (bit for
    bit), `curve` holding the points before it (`resume_point`). Returns the points."""
    from ..checkpoint import load_checkpoint, restore_training_state

    cfg = cfg.replace(iters=iters)
    policy = initial_policy(cfg).to(tq_device())
    optimizer, scheduler = make_optimizer(cfg, policy)
    samples_per_iter = cfg.batch_size * cfg.horizon
    ckpt_path = os.path.join(out_dir, "checkpoint.pt")
    curve = curve if curve is not None else PartialCurve(out_dir, {})
    if start:
        restore_training_state(load_checkpoint(ckpt_path), ckpt_path, policy, optimizer, scheduler)
    checkpoint = Checkpointer(ckpt_path, lambda it, extra: save_checkpoint(ckpt_path, cfg, policy, optimizer,
                                                                           scheduler, iteration=it),
                              cfg.checkpoint_every_s, ckpt_path if start else None, start)

    def evaluate_at(it: int) -> None:
        point = [it * samples_per_iter, *evaluate_fn(policy, cfg)]
        curve.add(point)
        progress(f"  samples {point[0]:>9d}  success {point[1]:.2f}  avg speed {point[2]}")

    with StopSignals() as signals, RunLoop(range(start, iters), signals, checkpoint,
                                            MetricsLog(out_dir, start, resumed=bool(start), tensorboard=False)) as loop:
        for it in loop:
            if eval_at(it):
                evaluate_at(it)
            t0 = time.time()
            metrics, traj = train_iteration(cfg, policy, optimizer, it)
            check_divergence(it, traj, policy)
            scheduler.step()
            loop.record({"iter": it, "samples": (it + 1) * samples_per_iter, **metrics, "wall_s": time.time() - t0})
        loop.stop_if_signalled(lambda name, done: f"stopped by {name} before iteration {done} of {out_dir}; "
                                                  f"the same command continues it")
        evaluate_at(iters)
        checkpoint.save(iters)
    return curve.points


def run_ppo(cfg: TrainConfig, ppo, iters: int, eval_at, evaluate_fn, out_dir: str, progress=print,
            curve: PartialCurve | None = None, start: int = 0) -> list:
    """PPO for `iters` iterations (`policies.ppo.trainer.train_ppo`, which checkpoints and
    resumes), evaluated before the first and after every iteration i with `eval_at(i + 1)`
    and after the last, each point added to `curve`. `start` > 0: continue from the
    checkpoint in `out_dir` (`resume_point`). Returns the points."""
    from ..ppo.network import actor_for
    from ..ppo.task import ppo_train_config
    from ..ppo.trainer import train_ppo

    ppo = ppo.replace(total_steps=iters * cfg.batch_size * cfg.horizon)
    ppo_cfg = ppo_train_config(cfg)
    curve = curve if curve is not None else PartialCurve(out_dir, {})
    if not start:
        untrained = actor_for(ppo_cfg, ppo, derived_generator(POLICY_WEIGHTS, cfg.seed))
        curve.add([0, *evaluate_fn(untrained, ppo_cfg)])   # an untrained actor, as BPTT's first
        progress(f"  samples {0:>9d}  success {curve.points[0][1]:.2f}  avg speed {curve.points[0][2]}")

    finished = [start]   # iterations done, for the message of an interrupted run

    def on_iteration(it, samples, actor):
        finished[0] = it + 1
        if eval_at(it + 1) or it + 1 == iters:
            curve.add([samples, *evaluate_fn(actor, ppo_cfg)])
            progress(f"  samples {samples:>9d}  success {curve.points[-1][1]:.2f}  avg speed {curve.points[-1][2]}")

    resume = os.path.join(out_dir, "checkpoint.pt") if start else None
    try:
        train_ppo(cfg, ppo, out_dir, progress=False, on_iteration=on_iteration, resume=resume, force=not start,
                  device=tq_device().type)
    except TrainingInterrupted as exc:   # its advice (train --resume) is not the comparison's
        name = signal.Signals(exc.signum).name
        raise TrainingInterrupted(f"stopped by {name} after PPO iteration {finished[0] - 1} of {out_dir}; "
                                  "the same command continues it", exc.signum) from None
    return curve.points


def samples_to_reach(curve: list, level: float) -> int | None:
    return next((samples for samples, success, _ in curve if success >= level), None)


SUCCESS_LEVELS = (0.5, 0.8, 0.9)
"""`samples_to_reach_success` in compare.json: the samples each method needs to first reach
these success rates (a fixed level is less at the mercy of one lucky evaluation than PPO's
best)."""
PLATEAU_FRACTION = 0.1
"""PPO's training reward has flattened when the last tenth of its iterations is above the
best tenth before it by less than this fraction of the run's gain."""


def tenth_bounds(n: int) -> list:
    """[lo, hi) of the ten tenths of n iterations: nine of n // 10 from the start, the last
    n // 10 at the end (iterations left over by the division fall between them)."""
    tenth = n // 10
    return [(k * tenth, (k + 1) * tenth) for k in range(9)] + [(n - tenth, n)]


def reward_plateau(rewards: list) -> dict:
    """Has a training reward curve stopped gaining? The mean reward per step of each tenth
    of the iterations (`tenths`); `total_gain` (the best tenth minus the first) and
    `last_tenth_gain` (the last tenth minus the best tenth before it, `best_earlier_tenth`,
    number `best_earlier_index` from 0); `flattened` when last_tenth_gain <
    PLATEAU_FRACTION x total_gain, or when the run gained nothing. On a rising curve the
    best earlier tenth is the second-to-last; on one that peaked and fell it is the peak,
    so that a partial recovery in the last tenth is not taken for a rise."""
    n = len(rewards)
    if n < 20:
        raise ValueError(f"a plateau needs at least 20 iterations, got {n}")
    tenths = [sum(rewards[lo:hi]) / (hi - lo) for lo, hi in tenth_bounds(n)]
    best_index = max(range(9), key=lambda k: tenths[k])
    first, best_earlier, last = tenths[0], tenths[best_index], tenths[-1]
    total_gain, last_gain = max(tenths) - first, last - best_earlier
    return {"tenths": tenths, "first_tenth": first, "best_earlier_tenth": best_earlier,
            "best_earlier_index": best_index, "last_tenth": last, "total_gain": total_gain,
            "last_tenth_gain": last_gain,
            "flattened": bool(total_gain <= 0 or last_gain < PLATEAU_FRACTION * total_gain)}


def method_setup(method: str, cfg: TrainConfig, ppo, budget: int, eval_every: int, episodes: int,
                 speed: float) -> dict:
    """What a method's curve depends on: a finished curve in the output folder with the same
    setup is reused, so that methods can run in separate processes into one folder."""
    setup = {"method": method, "budget": budget, "eval_every": eval_every, "episodes": episodes,
             "speed": speed, "config": cfg.to_dict()}
    if method == "ppo":
        from ..ppo.task import ppo_scene_options
        setup["ppo"] = ppo.to_dict()
        setup["ppo_scenes"] = ppo_scene_options(cfg)   # the scenes its environment draws
    return json.loads(json.dumps(setup))   # as read back from curve.json (tuples as lists)


def finished_curve(path: str, setup: dict) -> dict | None:
    """The `curve.json` at `path` if it holds a curve of `setup` (`same_setup`), else None."""
    try:
        with open(path) as f:
            saved = json.load(f)
    except (OSError, ValueError):
        return None
    return saved if isinstance(saved, dict) and same_setup(saved.get("setup"), setup) else None


_MISSING = object()


def same_setup(saved, setup: dict) -> bool:
    """Does a curve written with `saved` hold one of `setup`? Equal, except for config
    fields added since it was written (absent from `saved`) that hold their defaults: a
    new option's default computes what the code computed before it existed, so a
    comparison spanning an upgrade goes on."""
    from ..ppo.config import PPOConfig

    if not isinstance(saved, dict):
        return False
    # A PPO curve written before `ppo_scenes` was recorded drew random_scenes' defaults:
    # the paper config's scenes without gates.
    defaults = json.loads(json.dumps({"config": TrainConfig().to_dict(), "ppo": PPOConfig().to_dict(),
                                      "ppo_scenes": {**TrainConfig().scene_options(), "gates": False}}))
    return saved == _drop_new_defaults(setup, saved, defaults)


def _drop_new_defaults(current: dict, saved: dict, defaults: dict) -> dict:
    """`current` without the keys absent from `saved` whose values equal `defaults`' (nested)."""
    kept = {}
    for key, value in current.items():
        default = defaults.get(key, _MISSING)
        if key not in saved:
            if value != default:
                kept[key] = value
        elif isinstance(value, dict) and isinstance(saved[key], dict):
            kept[key] = _drop_new_defaults(value, saved[key], default if isinstance(default, dict) else {})
        else:
            kept[key] = value
    return kept


def compare(cfg: TrainConfig, budget: int, out_dir: str, eval_every: int, episodes: int = 32,
            speed: float = DEFAULT_SPEEDS[0], methods=METHODS, ppo=None, progress=print, device: str = "cpu") -> dict:
    """Train every method of `methods` for `budget` samples from `cfg` (its seed, batch,
    horizon; decay from `cfg.sim.decay_alpha`, which must be > 0; PPO's hyperparameters from
    `ppo`, a PPOConfig, Table S2 by default); write `out_dir/compare.json`,
    `out_dir/compare.png` and each method's log and `curve.json`. A method whose
    `out_dir/METHOD/curve.json` holds a finished curve of the same setup is not trained
    again but read; one interrupted (SIGINT/SIGTERM: TrainingInterrupted, or killed) with
    a partial curve of the same setup continues from its last checkpoint (`resume_point`).
    Returns the JSON. `device` ("cpu" or "cuda"): where every method trains and is
    evaluated."""
    use_device(device)
    samples_per_iter = cfg.batch_size * cfg.horizon
    if budget < samples_per_iter:
        raise ValueError(f"budget {budget} is below one iteration ({samples_per_iter} samples: "
                         f"batch_size {cfg.batch_size} x horizon {cfg.horizon})")
    if eval_every < samples_per_iter:
        raise ValueError(f"eval_every {eval_every} is below one iteration ({samples_per_iter} samples)")
    if cfg.sim.decay_alpha <= 0:
        raise ValueError("the decay run needs decay_alpha > 0 (bptt_no_decay is the alpha = 0 run)")
    if cfg.init_from:
        raise ValueError("every method of a comparison starts from its seed's random weights; "
                         f"init_from {cfg.init_from!r} is not allowed here")
    mixed = cfg.mixed_families()
    if mixed:
        raise ValueError("every method of a comparison trains on the same scenes, and PPO's environment "
                         f"has no extra family; extra_family {mixed[0][0]!r} is not allowed here")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    unknown = set(methods) - set(METHODS)
    if unknown:
        raise ValueError(f"unknown methods {sorted(unknown)}; known: {', '.join(METHODS)}")
    if "ppo" in methods and ppo is None:
        from ..ppo.config import PPOConfig
        ppo = PPOConfig()
    if ppo is not None:
        ppo.validate(samples_per_iter)
    ppo_scenes = None
    if "ppo" in methods:
        from ..ppo.task import ppo_scene_options
        ppo_scenes = ppo_scene_options(cfg)   # before any method trains: what PPO's environment cannot draw
    iters = math.ceil(budget / samples_per_iter)
    every = eval_every // samples_per_iter
    eval_at = lambda it: it % every == 0
    evaluate_fn = lambda policy, c: evaluate_policy(policy, c, speed, episodes, cfg.seed)
    os.makedirs(out_dir, exist_ok=True)
    curves, wall = {}, {}
    for method in methods:
        folder = os.path.join(out_dir, method)
        setup = method_setup(method, cfg, ppo, budget, eval_every, episodes, speed)
        saved = finished_curve(os.path.join(folder, "curve.json"), setup)
        if saved is not None:
            progress(f"{method}: reusing the finished curve in {folder}")
            curves[method], wall[method] = saved["curve"], saved["wall_s"]
            continue
        os.makedirs(folder, exist_ok=True)
        start, curve = resume_point(folder, setup, samples_per_iter, method) or (0, PartialCurve(folder, setup))
        if start:
            progress(f"{method}: continuing the interrupted run in {folder} at iteration {start} of {iters}")
        else:
            progress(f"{method}: {iters} iterations of {samples_per_iter} samples")
        if method == "ppo":
            curves[method] = run_ppo(cfg, ppo, iters, eval_at, evaluate_fn, folder, progress, curve, start)
        else:
            run_cfg = cfg if method == "bptt_decay" else cfg.replace(sim=cfg.sim.replace(decay_alpha=0.0))
            with RunLock(folder):  # a second compare training this method here is refused (PPO's run locks itself)
                curves[method] = run_bptt(run_cfg, iters, eval_at, evaluate_fn, folder, progress, curve, start)
        wall[method] = curve.wall_s()
        atomic_json(os.path.join(folder, "curve.json"), {"curve": curves[method], "wall_s": wall[method],
                                                         "setup": setup})
    result = {"curves": curves, "samples_to_reach_ppo_best": {},
              "samples_to_reach_success": {f"{level:g}": {m: samples_to_reach(c, level) for m, c in curves.items()}
                                           for level in SUCCESS_LEVELS}}
    rewards = read_rewards(os.path.join(out_dir, "ppo", "metrics.jsonl")) if "ppo" in curves else []
    if "ppo" in curves:
        best = max(success for _, success, _ in curves["ppo"])
        result["samples_to_reach_ppo_best"] = {m: samples_to_reach(c, best) for m, c in curves.items()}
        if len(rewards) >= 20:
            result["ppo_reward_plateau"] = reward_plateau(rewards)
    with atomic_folder(out_dir) as stage:  # the comparison, its setup and its figure, all or none
        atomic_json(os.path.join(stage, "compare.json"), result)
        atomic_json(os.path.join(stage, "compare_setup.json"),
                    {"budget": budget, "eval_every": eval_every, "episodes": episodes, "speed": speed,
                     "samples_per_iteration": samples_per_iter, "wall_s": wall, "config": cfg.to_dict(),
                     **({"ppo": ppo.to_dict(), "ppo_scenes": ppo_scenes} if "ppo" in curves else {})})
        figure(result, os.path.join(stage, "compare.png"), speed, rewards)
    return result


def read_rewards(path: str) -> list:
    """The training reward per step of each iteration of a PPO metrics.jsonl ([] if none)."""
    try:
        with open(path) as f:
            return [json.loads(line)["reward"] for line in f if line.strip()]
    except FileNotFoundError:
        return []


def atomic_json(path: str, data: dict) -> None:
    atomic_write_text(path, json.dumps(data, indent=1))


def figure(result: dict, path: str, speed: float, ppo_rewards: list | None = None) -> None:
    """Left: success rate against simulated samples per method (paper Fig. 6E style),
    PPO's best as a dashed line, dotted lines where BPTT with decay and PPO first reach
    it, the average speed of the successful episodes written at about 8 points per
    curve. Right, when `ppo_rewards` (per iteration) and the plateau are there: PPO's
    training reward per step and the means of its tenths, thick where they judge its plateau."""
    import matplotlib.pyplot as plt

    from .figures import save_figure

    plateau = result.get("ppo_reward_plateau")
    panels = 2 if plateau is not None and ppo_rewards else 1
    fig, axes = plt.subplots(1, panels, figsize=(6.4 * panels, 4.0), squeeze=False)
    ax = axes[0, 0]
    for i, (method, curve) in enumerate(result["curves"].items()):
        x = [p[0] for p in curve]
        y = [p[1] for p in curve]
        ax.plot(x, y, "o-", color=f"C{i}", label=LABELS[method], ms=3)
        every = max(1, math.ceil(len(curve) / 8))
        for samples, success, avg in curve[::every]:
            if avg is not None:
                ax.annotate(f"{avg:.1f}", (samples, success), textcoords="offset points", xytext=(0, 5),
                            fontsize=7, color=f"C{i}", ha="center")
    if "ppo" in result["curves"]:
        best = max(p[1] for p in result["curves"]["ppo"])
        ax.axhline(best, color="gray", ls="--", lw=0.8, label="PPO's best")
        for i, method in enumerate(result["curves"]):
            reach = result["samples_to_reach_ppo_best"].get(method)
            if reach is not None and method in ("bptt_decay", "ppo"):
                ax.axvline(reach, color=f"C{i}", ls=":", lw=0.8)
    ax.set(xlabel="simulated environment steps", ylabel=f"success rate (random scenes, {speed:g} m/s)",
           ylim=(-0.03, 1.05))
    ax.legend(fontsize=8, loc="center right")
    ax.set_title("numbers: average speed (m/s) of the successful episodes", fontsize=8)
    if panels == 2:
        ax = axes[0, 1]
        n = len(ppo_rewards)
        per_iter = result["curves"]["ppo"][-1][0] / n
        x = [(k + 1) * per_iter for k in range(n)]
        ax.plot(x, ppo_rewards, color="C2", lw=0.6, alpha=0.5, label="PPO, per iteration")
        for k, (mean, (lo, hi)) in enumerate(zip(plateau["tenths"], tenth_bounds(n), strict=True)):
            judged = k in (0, plateau["best_earlier_index"], 9)
            ax.plot([x[lo], x[hi - 1]], [mean] * 2, color="k", lw=2.5 if judged else 1,
                    label="tenth means (thick: those judged)" if k == 0 else None)
        verdict = "flattened" if plateau["flattened"] else "still rising"
        ax.set(xlabel="simulated environment steps", ylabel="training reward per step (-loss)",
               title=f"PPO's training reward: {verdict} (last tenth {plateau['last_tenth_gain']:+.3f} "
                     f"over the best earlier one; the run gained {plateau['total_gain']:.3f})")
        ax.title.set_fontsize(8)
        ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
