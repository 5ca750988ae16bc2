"""Placeholder for the `sim` verb (filled in by its owner)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add the verb to the parser (not yet implemented)."""
