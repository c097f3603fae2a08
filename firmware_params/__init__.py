"""The PX4 parameter files (QGroundControl ``.params``) the slope lander relies on; README.md says
what each sets and how to load it.

They ship as package data, so an installed wheel finds them the same way a checkout does: through
this package, never through a path relative to the repository.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["ALL_PARAMS", "directory", "path", "params_files"]

#: The merged file with every parameter of the component files (the demo's SITL loads it).
ALL_PARAMS = "slope_lander_all.params"


def directory() -> Path:
    """The directory holding the shipped files."""
    return Path(str(resources.files(__name__)))


def path(name: str) -> Path:
    """Path of the shipped file ``name`` (e.g. ``"offboard_failsafe.params"`` or ``"README.md"``)."""
    return directory() / name


def params_files() -> list[Path]:
    """Every shipped ``.params`` file, sorted by name."""
    return sorted(directory().glob("*.params"))
