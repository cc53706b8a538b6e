"""The shipped policies by name: a shipped policy is a `NAME.pt` in the package folder
`policies/pretrained/` (package data, so found through `importlib.resources` from any
directory after a plain `pip install`). Names are discovered, never listed here: a
`swarm.pt` dropped into the folder is shipped too. `taichi-quad list-pretrained`
(`policies.cli.pretrained`) lists them with their evaluations.
"""
from __future__ import annotations

import contextlib
import os
from importlib import resources

PACKAGE = "policies"
FOLDER = "pretrained"


def pretrained_dir():
    """The shipped policies' folder (a Traversable; a real folder for a normal install)."""
    return resources.files(PACKAGE).joinpath(FOLDER)


def shipped_names() -> list[str]:
    """Names of the shipped policies (`NAME.pt` files), sorted."""
    folder = pretrained_dir()
    with contextlib.suppress(FileNotFoundError, NotADirectoryError):
        return sorted(e.name[:-3] for e in folder.iterdir() if e.name.endswith(".pt") and e.is_file())
    return []


def shipped_path(name: str) -> str:
    """File path of a shipped policy; ValueError naming the shipped ones otherwise."""
    name = name[:-3] if name.endswith(".pt") else name
    if name not in shipped_names():
        raise ValueError(f"no shipped policy {name!r}; shipped: {', '.join(shipped_names()) or 'none'}")
    return os.fspath(pretrained_dir().joinpath(f"{name}.pt"))


def checkpoint_path(text: str) -> str:
    """`text` itself when it is an existing path or names no shipped policy, else the
    shipped policy's file: what `load_policy` and `Pilot.from_checkpoint` open, so that a
    missing file keeps its own error there."""
    if isinstance(text, str) and not os.path.exists(text) and "/" not in text and os.sep not in text:
        name = text[:-3] if text.endswith(".pt") else text
        if name in shipped_names():
            return shipped_path(name)
    return text


def resolve_checkpoint(text: str) -> str:
    """A checkpoint path as given, or the path of the shipped policy of that name."""
    if os.path.isfile(text):
        return text
    if os.sep not in text and "/" not in text and text[:-3 if text.endswith(".pt") else None] in shipped_names():
        return shipped_path(text)
    if os.path.exists(text):
        raise ValueError(f"{text} is not a file")
    raise ValueError(f"no file {text!r} and no shipped policy of that name "
                     f"(shipped: {', '.join(shipped_names()) or 'none'}; `taichi-quad list-pretrained`)")
