"""What a run folder's TensorBoard events hold beyond the per-iteration metrics' values:
scalar tags grouped by kind, and the run's hyperparameters.

- `scalar_tag`: `loss/...` for the loss and its terms (`loss`, `loss_velocity`, ...; PPO's
  `ppo_*loss`), `train/...` for everything else an iteration measures (success,
  speeds, gradient norm, learning rate, wall time, PPO's reward and statistics).
  `metrics.jsonl` keeps the plain names.
- `log_hparams`: the run's config (flattened, `sim.` fields prefixed) with its final
  metrics, shown in TensorBoard's HPARAMS tab.
"""
from __future__ import annotations

LOSS_GROUP, TRAIN_GROUP = "loss", "train"


def scalar_tag(name: str) -> str:
    """The TensorBoard tag of a metric: `loss/NAME` or `train/NAME`."""
    is_loss = name == "loss" or name.startswith("loss_") or (name.startswith("ppo_") and name.endswith("loss"))
    return f"{LOSS_GROUP if is_loss else TRAIN_GROUP}/{name}"


def hparams(config: dict, prefix: str = "") -> dict:
    """`config` (a `to_dict()`) flattened to TensorBoard's hyperparameter types: nested
    dicts as `prefix.field`, tuples and lists as text."""
    out = {}
    for key, value in config.items():
        if isinstance(value, dict):
            out.update(hparams(value, f"{prefix}{key}."))
        elif isinstance(value, bool | int | float | str):
            out[prefix + key] = value
        elif value is not None:
            out[prefix + key] = str(value)
    return out


def log_hparams(writer, config: dict, metrics: dict) -> None:
    """The run's hyperparameters with its last iteration's numeric metrics
    (`hparam/NAME`), into the run's own event folder."""
    final = {f"hparam/{k}": float(v) for k, v in metrics.items()
             if k != "iter" and isinstance(v, int | float) and not isinstance(v, bool)}
    if final:
        writer.add_hparams(hparams(config), final, run_name=".")
