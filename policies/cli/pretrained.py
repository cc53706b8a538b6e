"""`taichi-quad list-pretrained` and the CKPT argument of the commands: a checkpoint
file or a shipped policy's name (found by `policies.shipped`). A shipped policy's
evaluation is the `NAME.eval.json` beside it or, failing that, the folder's `eval.json`
when that file's `checkpoint` names `NAME.pt`. Its model card is the `NAME.md` beside
it; the card's `**Status:**` line is the status `list-pretrained` prints, and each of
its evaluation tables (between `<!-- evaluation: FILE -->` and `<!-- /evaluation -->`)
is `evaluation_table` of that file (tested).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

from ..shipped import pretrained_dir, resolve_checkpoint, shipped_names, shipped_path


def checkpoint_argument(text: str) -> str:
    """argparse `type=` of a CKPT argument: a file, or a shipped policy's name."""
    try:
        return resolve_checkpoint(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def evaluation_of(name: str) -> dict | None:
    """The evaluation report (eval.json) of a shipped policy, or None."""
    folder = pretrained_dir()
    own = folder.joinpath(f"{name}.eval.json")
    candidates = [own] if own.is_file() else []
    shared = folder.joinpath("eval.json")
    if shared.is_file():
        candidates.append(shared)
    for entry in candidates:
        try:
            report = json.loads(entry.read_text())
        except (OSError, ValueError):
            continue
        if entry is own or os.path.basename(str(report.get("checkpoint", ""))) == f"{name}.pt":
            return report
    return None


def headline(report: dict | None) -> str:
    """One line: episodes per row and the success rate per target speed, averaged over
    the scene families (with the best and worst family)."""
    if not report or not report.get("results"):
        return "no evaluation shipped"
    rows = report["results"]
    speeds = sorted({r["target_speed"] for r in rows})
    parts = []
    for v in speeds:
        at = [r for r in rows if r["target_speed"] == v]
        mean = sum(r["success_rate"] for r in at) / len(at)
        parts.append(f"{mean:.0%} at {v:g} m/s")
    families = sorted({r["scene"] for r in rows})
    first = [r for r in rows if r["target_speed"] == speeds[0]]
    best = max(first, key=lambda r: r["success_rate"])
    worst = min(first, key=lambda r: r["success_rate"])
    episodes = rows[0]["episodes"]
    noun = "family" if len(families) == 1 else "families"
    return (f"success over {len(families)} {noun} ({episodes} episodes each): {', '.join(parts)}; "
            f"at {speeds[0]:g} m/s best {best['scene']} {best['success_rate']:.0%}, "
            f"worst {worst['scene']} {worst['success_rate']:.0%}")


STATUS_PREFIX = "**Status:**"


def card_of(name: str) -> str | None:
    """The text of a shipped policy's model card (`NAME.md`), or None."""
    entry = pretrained_dir().joinpath(f"{name}.md")
    try:
        return entry.read_text(encoding="utf-8") if entry.is_file() else None
    except OSError:
        return None


def card_status(card: str | None) -> str:
    """The one-line status of a model card (its `**Status:**` line)."""
    for line in (card or "").splitlines():
        if line.startswith(STATUS_PREFIX):
            return line[len(STATUS_PREFIX):].strip()
    return "no model card"


def evaluation_table(report: dict) -> str:
    """The Markdown table of an evaluation report's rows, as the model cards hold it."""
    def cell(value):
        return "–" if value is None else f"{value:.2f}"

    lines = ["| scene | target speed (m/s) | episodes | success | collision | timeout | avg speed | peak speed |",
             "|---|---|---|---|---|---|---|---|"]
    for r in report["results"]:
        lines.append(f"| {r['scene']} | {r['target_speed']:g} | {r['episodes']} | {cell(r['success_rate'])} | "
                     f"{cell(r['collision_rate'])} | {cell(r['timeout_rate'])} | {cell(r.get('avg_speed'))} | "
                     f"{cell(r.get('peak_speed'))} |")
    return "\n".join(lines)


def listing() -> list[dict]:
    return [{"name": n, "path": shipped_path(n), "headline": headline(evaluation_of(n)),
             "status": card_status(card_of(n))} for n in shipped_names()]


def add_parser(sub) -> None:
    from .checks import writable_file_path
    from .options import add_command

    p = add_command(sub, "list-pretrained", help="the shipped policies, by name, with their evaluation headline",
                    description="The shipped policies, by name (use the name wherever a CKPT goes: "
                                "`taichi-quad eval single_agent`), with their evaluation headline.")
    p.add_argument("--json", metavar="OUT", type=writable_file_path, help="also write the list as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    items = listing()
    if not items:
        print("no shipped policies")
    width = max([len(i["name"]) for i in items] + [4])
    for item in items:
        print(f"{item['name']:<{width}s}  {item['status']}")
        print(f"{'':<{width}s}  {item['headline']}")
        print(f"{'':<{width}s}  {item['path']}")
    if args.json:
        from ..runfolder import atomic_write_text
        from .checks import overwrite_error

        shipped_files = [os.fspath(entry) for entry in pretrained_dir().iterdir()]
        why = overwrite_error({"--json": args.json}, {"a shipped policy's file": shipped_files})
        if why:
            print(f"taichi-quad list-pretrained: error: {why}", file=sys.stderr)
            return 2
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        atomic_write_text(args.json, json.dumps(items, indent=2))
    return 0
