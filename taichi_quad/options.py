"""A config's table of options: each dataclass field declares its range or its choices
beside its docstring (`option(...)`), and the rules that couple fields are one declared
list of `Rule`s. A config's `validate()` reads the table (`check_config`); the command
line reads the same table for an option's choices, its range in the help and its check
when the line is read (`policies.cli.options`). Nothing else states a field's range.

    dt: float = option(1 / 15, low=0, low_open=True, high=1.0, unit="s")
    '''The control step (s).'''
    RULES = (Rule("dt_jitter", lambda c: c.dt_jitter <= 0.3 * c.dt, "must be <= 0.3 dt"),)
"""
from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass


class ConfigError(ValueError):
    """A config field's value is refused. `owner` is the class's name, `field` the
    field at fault, `value` its value, `why` the reason; the message is
    "Owner.field = value: why"."""

    def __init__(self, owner: str, field: str, value, why: str):
        super().__init__(f"{owner}.{field} = {value!r}: {why}")
        self.owner, self.field, self.value, self.why = owner, field, value, why


@dataclass(frozen=True)
class Range:
    """Bounds of a number field (or of each number of a tuple field); None = unbounded."""
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    unit: str = ""

    def contains(self, x) -> bool:
        if self.low is not None and (x <= self.low if self.low_open else x < self.low):
            return False
        return not (self.high is not None and (x >= self.high if self.high_open else x > self.high))

    def text(self) -> str:
        """"in (0, 1]", ">= 1", "<= 10", with the unit: "in [0, 10] m"."""
        unit = f" {self.unit}" if self.unit else ""
        if self.low is not None and self.high is not None:
            return (f"in {'(' if self.low_open else '['}{_number(self.low)}, {_number(self.high)}"
                    f"{')' if self.high_open else ']'}{unit}")
        if self.low is not None:
            return f"{'>' if self.low_open else '>='} {_number(self.low)}{unit}"
        if self.high is not None:
            return f"{'<' if self.high_open else '<='} {_number(self.high)}{unit}"
        return "any finite number"


def _number(x) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e16 else f"{x:g}"


@dataclass(frozen=True)
class Rule:
    """A check that couples fields: `holds(config)` must be true, else `field` is
    refused with `why` (text, or a function of the config that gives it). A rule may
    name a field of a nested config (`SimConfig.depth_width` from `TrainConfig`):
    `owner` is then that class's name."""
    field: str
    holds: Callable
    why: str | Callable
    owner: str = ""


def option(default=dataclasses.MISSING, *, default_factory=dataclasses.MISSING, low=None, high=None,
           low_open: bool = False, high_open: bool = False, unit: str = "", choices=None):
    """A dataclass field with its range (`low`, `high`, open or closed ends, `unit`) or
    its `choices`, kept in the field's metadata for `check_config` and the command line."""
    metadata = {}
    if choices is not None:
        metadata["choices"] = tuple(choices)
    if low is not None or high is not None:
        metadata["range"] = Range(low, high, low_open, high_open, unit)
    return dataclasses.field(default=default, default_factory=default_factory, metadata=metadata)


def field_range(cls, name: str) -> Range | None:
    return _fields(cls)[name].metadata.get("range")


def field_choices(cls, name: str) -> tuple | None:
    return _fields(cls)[name].metadata.get("choices")


@functools.cache
def _fields(cls) -> dict[str, dataclasses.Field]:
    """A dataclass's fields by name (fixed per class: read once)."""
    return {f.name: f for f in dataclasses.fields(cls)}


def field_default(cls, name: str):
    f = _fields(cls)[name]
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


def value_error(cls, name: str, value) -> str | None:
    """Why `value` cannot stand in field `name` of `cls` on its own (None if it can):
    its type (`type_error`), then its declared range or choices. The rules that couple
    it to other fields are `check_config`'s."""
    default = field_default(cls, name)
    if dataclasses.is_dataclass(default):
        return None if isinstance(value, type(default)) else f"must be a {type(default).__name__}"
    why = type_error(value, default)
    if why:
        return why
    choices = field_choices(cls, name)
    if choices is not None and value not in choices:
        shown = ", ".join(repr(c) if c == "" else str(c) for c in choices)
        return f"must be one of {shown}"
    bounds = field_range(cls, name)
    if bounds is not None:
        values = value if isinstance(value, tuple) else (value,)
        if not all(bounds.contains(x) for x in values):
            return f"must {'hold numbers' if isinstance(value, tuple) else 'be'} {bounds.text()}"
    return None


def check_config(config, rules=()) -> None:
    """ConfigError naming the first field of `config` that its table refuses: every
    field's type, range and choices in declaration order, then the `rules`."""
    cls = type(config)
    for f in dataclasses.fields(cls):
        why = value_error(cls, f.name, getattr(config, f.name))
        if why:
            raise ConfigError(cls.__name__, f.name, getattr(config, f.name), why)
    for rule in rules:
        if not rule.holds(config):
            owner = rule.owner or cls.__name__
            holder = config.sim if owner != cls.__name__ and hasattr(config, "sim") else config
            why = rule.why(config) if callable(rule.why) else rule.why
            raise ConfigError(owner, rule.field, getattr(holder, rule.field), why)


def rule_fields(rules) -> frozenset[str]:
    """The fields the rules couple (checked once a configuration is assembled)."""
    return frozenset(rule.field for rule in rules)


def type_error(value, default) -> str | None:
    """Why `value` cannot stand in a config field whose default is `default` (None if it
    can): bools only for bool fields, ints (not floats, not bools) for int fields, finite
    real numbers for float fields, tuples of finite numbers of the default's length."""
    if isinstance(default, bool):
        return None if isinstance(value, bool) else "must be a bool (true or false)"
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            return "must be an integer"
        return None
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return "must be a number"
        return None if math.isfinite(value) else "must be finite"
    if isinstance(default, tuple):
        integers = all(isinstance(x, int) and not isinstance(x, bool) for x in default)
        if not isinstance(value, tuple) or len(value) != len(default):
            return f"must be a tuple of {len(default)} {'integers' if integers else 'numbers'}"
        for x in value:
            if isinstance(x, bool) or not isinstance(x, int if integers else (int, float)):
                return f"must be a tuple of {len(default)} {'integers' if integers else 'numbers'}"
            if not math.isfinite(x):
                return "must hold finite numbers (no NaN or inf)"
        return None
    if isinstance(default, str):
        return None if isinstance(value, str) else "must be a string"
    return None
