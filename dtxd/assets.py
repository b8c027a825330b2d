"""The files that ship inside the package: the trained checkpoints, their configs, the service files."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

DEFAULT_MODEL = "models/default/dtxnet-1-.pt"  # the default controller's checkpoint (docs/experiments.md)


def path(name: str) -> Path:
    """A shipped file by its name inside the package (e.g. DEFAULT_MODEL), from a clone or an installed wheel."""
    # An installed wheel is a folder on disk, so the resource is a real path that torch and tomllib can open.
    return Path(str(files("dtxd") / name))


def models() -> Path:
    """The folder of the shipped checkpoints (dtxnet-<type>.pt)."""
    return path("models")
