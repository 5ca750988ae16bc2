"""Core verbs: ``design``, ``gains``, ``sim`` (no network code)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add the core verbs to the ``spider-hil`` parser."""
    # Each verb lives in its own module; they add themselves here.
    from . import design_cmd, gains_cmd, sim_cmd

    for mod in (design_cmd, gains_cmd, sim_cmd):
        mod.register(sub)
