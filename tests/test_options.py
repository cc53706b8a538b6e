"""The table of options (taichi_quad.options): every config field declares its range or
choices, the command line and `validate()` read the same table and refuse the same
values with the same reason, and the rules that couple fields name the field at fault."""
import argparse
import dataclasses
import math
import re

import pytest

from policies.cli.options import field_type
from policies.config import TRAIN_RULES, TrainConfig
from policies.ppo.config import PPOConfig
from taichi_quad import Airframe, SimConfig
from taichi_quad.config import SIM_RULES
from taichi_quad.options import ConfigError, Range, field_choices, field_default, field_range, value_error

CLASSES = (SimConfig, TrainConfig, PPOConfig, Airframe)
FREE_TEXT = {(TrainConfig, "init_from")}
"""String fields without a fixed set: a checkpoint path or a shipped policy's name."""


def numeric_fields(cls):
    for f in dataclasses.fields(cls):
        default = field_default(cls, f.name)
        if isinstance(default, bool) or dataclasses.is_dataclass(default):
            continue
        if isinstance(default, (int, float, tuple)):
            yield f.name, default


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_every_field_declares_its_range_or_choices(cls):
    for f in dataclasses.fields(cls):
        default = field_default(cls, f.name)
        if isinstance(default, bool) or dataclasses.is_dataclass(default):
            continue
        if isinstance(default, str):
            assert field_choices(cls, f.name) or (cls, f.name) in FREE_TEXT, f.name
            if field_choices(cls, f.name):
                assert default in field_choices(cls, f.name), f.name
        else:
            bounds = field_range(cls, f.name)
            assert bounds is not None, f.name
            values = default if isinstance(default, tuple) else (default,)
            assert all(bounds.contains(x) for x in values), (f.name, default)


def _outside(bounds: Range, default):
    """A value of the field's type just outside its range (None where it has no bound)."""
    integer = isinstance(default, int) or (isinstance(default, tuple) and all(isinstance(x, int) for x in default))
    if bounds.high is not None:
        x = bounds.high if bounds.high_open else (bounds.high + 1 if integer else bounds.high * 1.01 + 1e-9)
    else:
        x = bounds.low if bounds.low_open else (bounds.low - 1 if integer else bounds.low - abs(bounds.low) * 0.01
                                                - 1e-9)
    x = int(x) if integer else float(x)
    return tuple(x for _ in default) if isinstance(default, tuple) else x


@pytest.mark.parametrize("cls", (SimConfig, TrainConfig, PPOConfig), ids=lambda c: c.__name__)
def test_the_parser_and_the_dataclass_refuse_the_same_out_of_range_value_with_the_same_reason(cls):
    checked = 0
    for name, default in numeric_fields(cls):
        bounds = field_range(cls, name)
        bad = _outside(bounds, default)
        why = value_error(cls, name, bad)
        assert why and bounds.text() in why, (name, bad, why)
        with pytest.raises(ConfigError) as info:
            cls(**{name: bad}) if cls is not TrainConfig or name != "batch_size" else TrainConfig(batch_size=bad)
        assert info.value.field == name and info.value.why == why
        text = ",".join(str(x) for x in bad) if isinstance(bad, tuple) else str(bad)
        with pytest.raises(argparse.ArgumentTypeError, match=re.escape(why)):
            field_type(name, cls, default)(text)
        checked += 1
    assert checked >= 8


def test_ranges_are_open_or_closed_as_declared():
    closed, open_low = Range(0, 1), Range(0, 10, low_open=True)
    assert closed.contains(0) and closed.contains(1) and not closed.contains(1.0000001)
    assert not open_low.contains(0) and open_low.contains(1e-12) and open_low.contains(10)
    assert closed.text() == "in [0, 1]" and open_low.text() == "in (0, 10]"
    assert Range(low=1).text() == ">= 1" and Range(0, 1, unit="s").text() == "in [0, 1] s"
    assert value_error(SimConfig, "dt", math.nan) == "must be finite"


@pytest.mark.parametrize("rules, make, field", [
    (SIM_RULES, lambda: SimConfig(dt_jitter=0.05), "dt_jitter"),
    (SIM_RULES, lambda: SimConfig(drag_linear=0.05, drag_linear_spread=0.06), "drag_linear_spread"),
    (SIM_RULES, lambda: SimConfig(disturbance_tau=0.1), "disturbance_tau"),
    (TRAIN_RULES, lambda: TrainConfig(margin_min=0.5), "margin_min"),
    (TRAIN_RULES, lambda: TrainConfig(batch_size=6, group_sizes=(4, 4)), "group_sizes"),
    (TRAIN_RULES, lambda: TrainConfig(extra_family_probability=0.5), "extra_family_probability"),
    (TRAIN_RULES, lambda: TrainConfig(sim=SimConfig(depth_width=30)), "depth_width"),
    (TRAIN_RULES, lambda: TrainConfig(sim=SimConfig(depth_width=16)), "depth_width"),
    (TRAIN_RULES, lambda: TrainConfig(scene_distribution="legacy", ground_voxels=True), "scene_distribution"),
])
def test_each_rule_names_its_field_and_the_field_values_alone_pass(rules, make, field):
    assert field in {rule.field for rule in rules}
    with pytest.raises(ConfigError) as info:
        make()
    assert info.value.field == field
    assert str(info.value).startswith(f"{info.value.owner}.{field} = ")


def test_a_coupled_field_alone_passes_the_parser_and_is_judged_with_its_partner():
    # dt_jitter 0.05 is inside its own range; the rule against dt refuses it once assembled
    assert field_type("dt_jitter", SimConfig, SimConfig().dt_jitter)("0.05") == 0.05
    assert SimConfig(dt=0.2, dt_jitter=0.05).dt_jitter == 0.05


def test_the_command_lines_choices_are_the_tables():
    from policies.cli.main import build_parser

    parser = build_parser()
    train = next(a for a in parser._subparsers._group_actions[0].choices["train"]._actions
                 if "--decay-mode" in a.option_strings)
    assert tuple(train.choices) == field_choices(SimConfig, "decay_mode")

