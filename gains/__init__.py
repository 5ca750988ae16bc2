"""The shipped gain tables (``*.npz``), installed as the package ``spider_hil.gains``.

This folder is their source: ``spider-hil gains build gains/<name>.toml`` writes
``gains/<name>.npz`` next to its spec, and setup.py maps the package ``spider_hil.gains`` to
this folder, so the wheel carries the tables as package data and an editable install finds
them here. Code reaches them with :func:`table_path` (through :mod:`importlib.resources`),
never by a path relative to a source file.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["table_path", "tables_dir"]


def tables_dir() -> Path:
    """The folder that holds the shipped tables.

    Returns
    -------
    Path
        ``gains/`` in a source checkout (editable install), ``…/site-packages/spider_hil/
        gains/`` in an installed wheel.

    Raises
    ------
    RuntimeError
        The package is not on the file system (imported from a zip archive): the service
        hashes the table file and looks up ``gains`` commands next to it, so it needs a
        real folder. pip always installs a wheel unpacked.
    """
    root = resources.files(__name__)
    if not isinstance(root, Path):
        raise RuntimeError(f"spider_hil.gains is not a folder on disk ({root!r})")
    return root


def table_path(name: str) -> Path:
    """Path of the shipped table ``name``.

    Parameters
    ----------
    name : str
        Table name with or without ``.npz`` (``"sched-1deg-vel"``).

    Returns
    -------
    Path
        The table file (it may not exist: a name that is not shipped).
    """
    return tables_dir() / (name if name.endswith(".npz") else f"{name}.npz")
