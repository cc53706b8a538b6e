"""MkDocs hooks for the documentation site (`mkdocs.yml`, `make docs`).

- The shipped policies' model cards (`policies/pretrained/NAME.md`) and the figures
  under `policies/pretrained/` are published as `pretrained/...`, so that the pages can
  show them without copies under `docs/`.
- `<!-- generated: presets -->` in a page is replaced by the table of training presets,
  generated from `policies.config` (`PRESETS`, `preset`), so it never disagrees
  with the code.
"""
from __future__ import annotations

import dataclasses
import os

from mkdocs.structure.files import File

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PRETRAINED = os.path.join(ROOT, "policies", "pretrained")
FIGURES = (".png", ".gif")
PRESETS_MARKER = "<!-- generated: presets -->"


def _pretrained_files():
    """(path relative to policies/pretrained, absolute path) of the cards and figures."""
    for folder, _, names in os.walk(PRETRAINED):
        for name in sorted(names):
            path = os.path.join(folder, name)
            rel = os.path.relpath(path, PRETRAINED).replace(os.sep, "/")
            card = name.endswith(".md") and folder == PRETRAINED and name != "README.md"
            if card or name.endswith(FIGURES):
                yield rel, path


def on_files(files, config):
    for rel, path in _pretrained_files():
        files.append(File.generated(config, f"pretrained/{rel}", abs_src_path=path))
    return files


def _flatten(config, prefix=""):
    out = {}
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if dataclasses.is_dataclass(value):
            out.update(_flatten(value, f"{prefix}{field.name}."))
        else:
            out[prefix + field.name] = value
    return out


def presets_table() -> str:
    """Markdown table: each preset, what it is for, and the fields it sets otherwise than `paper`."""
    from policies.config import PRESETS, preset

    base = _flatten(preset("paper"))
    rows = ["| preset | what it is | fields set otherwise than `paper` |", "|---|---|---|"]
    for name, what in PRESETS.items():
        changed = {k: v for k, v in _flatten(preset(name)).items() if base.get(k) != v and k != "sim.batch_size"}
        sets = ", ".join(f"`{k}={v!r}`" for k, v in changed.items()) or "(the defaults)"
        rows.append(f"| `{name}` | {what} | {sets} |")
    return "\n".join(rows)


def on_page_markdown(markdown, page, config, files):
    if PRESETS_MARKER in markdown:
        markdown = markdown.replace(PRESETS_MARKER, presets_table())
    return markdown
