"""The ``spider-hil`` command line.

The core registers its own verbs; the other packages register theirs through the
``spider_hil.commands`` entry-point group (pyproject.toml), which this module reads with
:mod:`importlib.metadata`. The core so names no network package, and imports one only when
a parser with every installed verb is built:

- core (:mod:`spider_hil.cli.core`): ``design``, ``gains``, ``sim``, ``fit``, ``reproduce``
- :mod:`sim_backend.cli`: ``plant``, ``netem``
- :mod:`bridge.tools.cli`: ``serve``, ``cmd``, ``fly``, ``watch``, ``foxglove``, ``router``, ``log``
- :mod:`bridge.tools.lab.cli`: ``lab``

An entry point names a callable ``register(subparsers)``; every sub-parser it adds sets
``func=callable(args) -> int``. The group is part of the installed distribution's metadata:
a source tree that was never installed (``pip install -e .``) has the core's verbs only.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points

__all__ = ["main", "build_parser", "ENTRY_POINT_GROUP"]

#: The entry-point group of the verbs outside the core, added in the order of their names.
ENTRY_POINT_GROUP = "spider_hil.commands"


def build_parser() -> argparse.ArgumentParser:
    """Build the full argument parser: the core's verbs, then every registered group's."""
    from spider_hil import __version__

    from . import core

    parser = argparse.ArgumentParser(
        prog="spider-hil",
        description="Hardware-in-the-loop flight bridge for the Parrot Rolling Spider.",
    )
    parser.add_argument("--version", action="version", version=f"spider-hil {__version__}")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    core.register(sub)
    outer = sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda ep: ep.name)
    for ep in outer:
        ep.load()(sub)
    if not outer:
        parser.epilog = (f"Only the core's verbs: no {ENTRY_POINT_GROUP!r} entry points are "
                         "installed (install the distribution: pip install -e .).")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``spider-hil`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except UserError as exc:
        print(f"spider-hil {args.verb}: error: {exc}", file=sys.stderr)
        return 2


class UserError(Exception):
    """A user mistake: printed as one clear line, exit status 2, no traceback."""


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
