"""Every field of TrainConfig and SimConfig as a command-line option (`--decay-alpha 0`)."""
from __future__ import annotations

import argparse
import dataclasses

from taichi_quad import SimConfig

from ..bptt.config import TrainConfig


def _parse_bool(text: str) -> bool:
    low = text.lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def _parser_for(default):
    if isinstance(default, bool):
        return _parse_bool
    if isinstance(default, int):
        return int
    if isinstance(default, float):
        return float
    if isinstance(default, tuple):
        return lambda s: tuple(float(x) for x in s.split(","))
    return str


def _fields(cls):
    instance = cls() if cls is SimConfig else TrainConfig()
    for f in dataclasses.fields(cls):
        if f.name == "sim":
            continue
        yield f.name, getattr(instance, f.name)


def add_config_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("training and simulation fields (override the preset)")
    seen = set()
    for cls in (TrainConfig, SimConfig):
        for name, default in _fields(cls):
            if name in seen:
                continue
            seen.add(name)
            group.add_argument("--" + name.replace("_", "-"), dest="cfg_" + name,
                               type=_parser_for(default), default=None, metavar=type(default).__name__.upper())


def apply_config_options(cfg: TrainConfig, args: argparse.Namespace) -> TrainConfig:
    """Return `cfg` with every option given on the command line applied."""
    train_changes, sim_changes = {}, {}
    train_names = {n for n, _ in _fields(TrainConfig)}
    sim_names = {n for n, _ in _fields(SimConfig)}
    for key, value in vars(args).items():
        if not key.startswith("cfg_") or value is None:
            continue
        name = key[4:]
        if name in train_names:
            train_changes[name] = value
        if name in sim_names:
            sim_changes[name] = value
    sim_changes.pop("batch_size", None)  # TrainConfig.batch_size is the one home; sim follows it
    sim = dataclasses.replace(cfg.sim, **sim_changes)
    cfg = dataclasses.replace(cfg, **train_changes, sim=sim)
    cfg.validate()
    return cfg
