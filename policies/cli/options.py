"""Command-line options that explain themselves.

Every field of `TrainConfig` and `SimConfig` is an option (`--decay-alpha 0`) whose help
is the field's docstring (read with `ast` from the class's source: the string literal
that follows each field), its default, the presets that change it and, for a fixed set,
its choices. Values are checked when the command line is parsed against the field's
entry in the config's table (`taichi_quad.options`: its type, its declared range or
choices), then, once the whole configuration is assembled, against the table's rules
that couple fields (`dt_jitter` against `dt`, the depth image size against the
network); every message names the option, taken from the refused field
(`ConfigError.field`), never parsed out of a message.

`--config FILE.json` starts from a saved `config.json` (a run's own); options given on
the command line override it.

Also here: the parser class of every command (`CLIParser`: an error is one line, exit
status 2), its help formatter (defaults shown) and `add_command`.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import json
import sys
import textwrap

from taichi_quad import SimConfig
from taichi_quad.config import SIM_RULES
from taichi_quad.options import ConfigError, field_choices, field_range, rule_fields, value_error

from ..config import PRESETS, TRAIN_RULES, TrainConfig, preset
from ..runfolder import RUN_RECORD

# -- the parser every command uses ----------------------------------------------------------


class CLIParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr (no usage block, no
    traceback) and exit status 2: `taichi-quad eval: error: argument --episodes: ...`."""

    def error(self, message: str):  # noqa: D401 - argparse's API
        message = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class HelpFormatter(argparse.HelpFormatter):
    """Appends `(default: X)` to an option's help unless the help already states it
    or there is no meaningful default (None, False of a switch)."""

    def __init__(self, prog, **kwargs):
        kwargs.setdefault("max_help_position", 34)
        super().__init__(prog, **kwargs)

    def _get_help_string(self, action):
        help_text = action.help or ""
        if "%(default)" in help_text or "default" in help_text.lower():
            return help_text
        default = action.default
        if default is None or default is argparse.SUPPRESS or isinstance(default, bool):
            return help_text
        if not action.option_strings and action.nargs not in ("?", "*"):
            return help_text
        if isinstance(default, (list, tuple)):
            default = ",".join(f"{x:g}" if isinstance(x, float) else str(x) for x in default)
        return f"{help_text} (default: {str(default).replace('%', '%%')})"


def add_command(sub, name: str, help: str, description: str | None = None) -> argparse.ArgumentParser:
    """A subcommand parser with this module's formatter (and the parent's CLIParser)."""
    return sub.add_parser(name, help=help, description=description or help, formatter_class=HelpFormatter)


def add_device(parser: argparse.ArgumentParser) -> None:
    """`--device cpu|cuda`: where the simulator's kernels, the policy and everything
    between them run (`policies.device`)."""
    from ..device import DEVICES

    parser.add_argument("--device", choices=DEVICES, default="cpu",
                        help="where the simulator's kernels, the policy, the rollout and the loss run: cpu "
                             "(default) or cuda (a GPU; the same episodes; checkpoints load on either)")


def device_refused(args, command: str) -> bool:
    """Start `args.device` (`policies.device.use_device`) before a command's progress bar
    or outputs; True, with its one line printed, when this machine does not have it."""
    import sys

    from ..device import DeviceError, use_device

    try:
        use_device(args.device)
    except DeviceError as exc:
        print(f"taichi-quad {command}: error: {exc}", file=sys.stderr)
        return True
    return False


def add_quiet(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quiet", "-q", action="store_true",
                        help="no progress bar (the results are still printed)")


# -- field docstrings -------------------------------------------------------------------------


@functools.cache
def field_docs(cls) -> dict[str, str]:
    """{field name: docstring} of a dataclass, from its source: the string literal that
    follows a field's annotated assignment (whitespace collapsed)."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    tree = ast.parse(source)
    node = next(n for n in tree.body if isinstance(n, ast.ClassDef))
    docs = {}
    body = node.body
    for stmt, nxt in zip(body, body[1:] + [None], strict=True):
        if (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name) and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)):
            docs[stmt.target.id] = " ".join(nxt.value.value.split())
    return docs


def _config_fields():
    """(name, owner class, default) of every option-generated field, TrainConfig first;
    a name in both (batch_size) belongs to TrainConfig."""
    train, sim = TrainConfig(), SimConfig()
    seen = set()
    for cls, instance in ((TrainConfig, train), (SimConfig, sim)):
        for f in dataclasses.fields(cls):
            if f.name in seen or dataclasses.is_dataclass(getattr(instance, f.name)):
                continue  # sim, SimConfig.airframe: set through --config or the Python API
            seen.add(f.name)
            yield f.name, cls, getattr(instance, f.name)


def option_name(field: str) -> str:
    return "--" + field.replace("_", "-")


def _format_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (tuple, list)):
        return ",".join(_format_value(v) for v in value)
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


@functools.cache
def _preset_configs() -> dict[str, TrainConfig]:
    """Every preset's config, built once per process (the help of each of ~85 fields
    reads them all; read only)."""
    return {p: preset(p) for p in PRESETS}


def _preset_differences(name: str, cls) -> list[str]:
    base = TrainConfig() if cls is TrainConfig else TrainConfig().sim
    out = []
    for p, cfg in _preset_configs().items():
        value = getattr(cfg if cls is TrainConfig else cfg.sim, name)
        if value != getattr(base, name):
            out.append(f"{p} {_format_value(value)}")
    return out


def field_help(name: str, cls, default) -> str:
    doc = field_docs(cls).get(name, "")
    changed = _preset_differences(name, cls)
    if changed:
        others = [p for p in PRESETS if not any(c.split(" ")[0] == p for c in changed)]
        extra = f"default: {_format_value(default)} ({', '.join(others)}); " + "; ".join(changed)
    else:
        extra = f"default: {_format_value(default)}"
    return f"{doc} [{extra}]".replace("%", "%%").strip()


# -- parsing one field -----------------------------------------------------------------------

def coupled_fields() -> frozenset[str]:
    """Fields whose allowed values depend on another field (the `SIM_RULES` and
    `TRAIN_RULES` name them): checked once the configuration is assembled
    (`apply_config_options`), the others as soon as they are parsed."""
    return rule_fields(SIM_RULES) | rule_fields(TRAIN_RULES)


def parse_bool(text: str) -> bool:
    low = str(text).strip().lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _parse_text(text: str, default):
    from .checks import finite_float, float_list

    if isinstance(default, bool):
        return parse_bool(text)
    if isinstance(default, int):
        from .checks import int_in_range
        return int_in_range(None, None)(text)
    if isinstance(default, float):
        return finite_float(text)
    if isinstance(default, tuple):
        integers = all(isinstance(x, int) and not isinstance(x, bool) for x in default)
        values = tuple(float_list(_parse_int if integers else finite_float)(text))
        if len(values) != len(default):
            raise argparse.ArgumentTypeError(f"expected {len(default)} comma-separated numbers, got {text!r}")
        return values
    return str(text)


def _parse_int(text) -> int:
    from .checks import int_in_range
    return int_in_range(None, None)(text)


def field_type(name: str, cls, default):
    """argparse `type=` for one field: parse the text, then check the value alone against
    the field's declared type and range (`taichi_quad.options.value_error`); a field that
    a rule couples to another is checked with them once the configuration is assembled."""
    def check(text):
        value = _parse_text(text, default)
        why = value_error(cls, name, value)
        if why:
            raise argparse.ArgumentTypeError(f"{why}, got {_format_value(value)}")
        return value
    check.__name__ = type(default).__name__
    return check


FIELD_METAVARS = {"init_from": "CKPT"}
"""Placeholders of options whose value is not a plain number or text."""


def _metavar(default, choices) -> str | None:
    if choices:
        return None
    if isinstance(default, bool):
        return "{true,false}"
    if isinstance(default, tuple):
        return "X,Y,Z" if len(default) == 3 else ",".join(f"V{i + 1}" for i in range(len(default)))
    return {int: "INT", float: "FLOAT", str: "TEXT"}.get(type(default), "VALUE")


def load_config_file(text: str) -> TrainConfig:
    """argparse `type=` of `--config`: a saved config.json (TrainConfig.to_dict)."""
    try:
        with open(text) as f:
            data = json.load(f)
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"cannot read {text}: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"{text} is not JSON: {exc}") from None
    if not isinstance(data, dict):
        raise argparse.ArgumentTypeError(f"{text} holds no config object")
    data = {k: v for k, v in data.items() if k != RUN_RECORD}  # how the run was started, not its config
    try:
        return TrainConfig.from_dict(data)
    except (ValueError, TypeError) as exc:
        raise argparse.ArgumentTypeError(f"{text} is not a valid TrainConfig: {exc}") from None


def run_preset(args) -> str | None:
    """The preset a run starts from, for its config.json: None when it starts from a
    checkpoint (`--resume`) or a config file (`--config`)."""
    return None if args.resume or getattr(args, "config", None) else args.preset


def add_preset_option(parser: argparse.ArgumentParser, default: str = "quick") -> None:
    """`--preset NAME`, its choices and what each sets (from `PRESETS`)."""
    presets = "; ".join(f"{name}: {what}" for name, what in PRESETS.items())
    parser.add_argument("--preset", default=default, choices=list(PRESETS),
                        help=f"starting configuration (default {default}). {presets}".replace("%", "%%"))


def add_config_options(parser: argparse.ArgumentParser) -> None:
    """`--config FILE` and one option per TrainConfig/SimConfig field (dest `cfg_NAME`,
    default None = keep the starting configuration's value)."""
    parser.add_argument("--config", metavar="FILE.json", type=load_config_file, default=None,
                        help="start from this saved config.json (a run's own, e.g. runs/quick/config.json) "
                             "instead of the preset; options given here override it")
    groups = {TrainConfig: parser.add_argument_group("training (TrainConfig fields; override the preset)"),
              SimConfig: parser.add_argument_group("simulation (SimConfig fields; override the preset)")}
    for name, cls, default in _config_fields():
        choices = field_choices(cls, name)
        groups[cls].add_argument(option_name(name), dest="cfg_" + name, default=None,
                                 type=field_type(name, cls, default), choices=choices,
                                 metavar=FIELD_METAVARS.get(name) or _metavar(default, choices),
                                 help=field_help(name, cls, default))
    _add_retired_options(groups[TrainConfig], set(flag_names(parser)))


def add_field_options(parser, cls, names, prefix: str = "", dest_prefix: str = "", default_text: str = "") -> None:
    """Options for the fields `names` of config class `cls` (`--PREFIXNAME`, dest
    `DEST_PREFIXname`, default None = the command's starting configuration, shown as
    `default_text` or the field's default): the field's docstring as help, its table's
    type, range and choices, as `train` has them."""
    from taichi_quad.options import field_default

    docs = field_docs(cls)
    for name in names:
        default = field_default(cls, name)
        choices = field_choices(cls, name)
        bounds = field_range(cls, name)
        where = f" ({bounds.text()})" if bounds is not None else ""
        shown = (default_text or "{}").format(_format_value(default))
        parser.add_argument("--" + prefix + name.replace("_", "-"), dest=dest_prefix + name, default=None,
                            type=field_type(name, cls, default), choices=choices,
                            metavar=_metavar(default, choices),
                            help=f"{docs.get(name, name)}{where} [default: {shown}]"
                            .replace("%", "%%"))


RETIRED_OPTIONS = {
    # Options of fields that no longer exist, still accepted: flag -> (type, help, the
    # {field: value} changes a given value makes).
    "--split-obstacle-loss": (parse_bool, "retired: true is --obstacle-loss code (the published code's "
                              "split clearance/collision terms), false keeps the form",
                              lambda on: {"obstacle_loss": "code"} if on else {}),
    "--obstacle-split-weights": (None, "retired: W1,W2 are --loss-clearance W1 --loss-collision W2",
                                 lambda w: {"loss_clearance": w[0], "loss_collision": w[1]}),
}
"""Flags of taichi-quad 0.1.0 whose fields were replaced (every flag that existed keeps
working); added only while their field is gone and the fields they set exist."""


def _add_retired_options(group, existing: set[str]) -> None:
    from .checks import finite_float, float_list

    fields = {name for name, _, _ in _config_fields()}
    for flag, (type_, help_text, _) in RETIRED_OPTIONS.items():
        if flag[2:].replace("-", "_") in fields or flag in existing:
            continue
        if type_ is None:
            def type_(text):
                values = float_list(finite_float)(text)
                if len(values) != 2 or any(v < 0 for v in values):
                    raise argparse.ArgumentTypeError(f"expected two numbers >= 0, got {text!r}")
                return values
        group.add_argument(flag, dest="retired_" + flag[2:].replace("-", "_"), default=None, type=type_,
                           metavar="{true,false}" if type_ is parse_bool else "W1,W2", help=help_text)


def config_changes(args: argparse.Namespace) -> dict[str, object]:
    """{field: value} of every config option given on the command line."""
    changes = {}
    for key, value in vars(args).items():
        if value is None:
            continue
        if key.startswith("retired_"):
            changes.update(RETIRED_OPTIONS["--" + key[8:].replace("_", "-")][2](value))
    changes.update({k[4:]: v for k, v in vars(args).items() if k.startswith("cfg_") and v is not None})
    return changes


def apply_config_options(cfg: TrainConfig, args: argparse.Namespace) -> TrainConfig:
    """Return `cfg` (or the `--config` file's configuration) with every option given on
    the command line applied, validated; ValueError names the option at fault."""
    base = getattr(args, "config", None)
    if base is not None:
        if getattr(args, "resume", None):
            raise ValueError("argument --config: not with --resume (a checkpoint carries its own config; "
                             "override single fields with their options)")
        cfg = base
    train_names = {f.name for f in dataclasses.fields(TrainConfig)} - {"sim"}
    sim_names = {f.name for f in dataclasses.fields(SimConfig)}
    changes = config_changes(args)
    train_changes = {k: v for k, v in changes.items() if k in train_names}
    sim_changes = {k: v for k, v in changes.items() if k in sim_names and k not in train_names}
    try:
        sim = dataclasses.replace(cfg.sim, **sim_changes, batch_size=train_changes.get("batch_size",
                                                                                      cfg.batch_size))
        out = dataclasses.replace(cfg, **train_changes, sim=sim)
        out.validate()
    except ConfigError as exc:
        option = option_name(exc.field)
        if exc.field in changes:
            raise ValueError(f"argument {option}: {exc.why}, got {_format_value(exc.value)}") from None
        raise ValueError(f"{exc} (option {option})") from None
    return out


def check_config_options(parser: argparse.ArgumentParser, args: argparse.Namespace, cfg: TrainConfig) -> TrainConfig:
    """`apply_config_options` at parse time: an error ends the command line's parse
    (one line, exit status 2)."""
    try:
        return apply_config_options(cfg, args)
    except ValueError as exc:
        parser.error(str(exc))
        raise  # unreachable: parser.error exits


def flag_names(parser: argparse.ArgumentParser) -> list[str]:
    """Every long option a parser accepts (tests compare it with the flags of old)."""
    return sorted(s for a in parser._actions for s in a.option_strings if s.startswith("--"))


if __name__ == "__main__":  # pragma: no cover - a quick look at the generated help
    p = CLIParser(prog="options", formatter_class=HelpFormatter)
    add_config_options(p)
    p.print_help(sys.stdout)
