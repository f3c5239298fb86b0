"""Placeholder: `rdv-sumo batch` is being built."""

from __future__ import annotations

import argparse


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register the `batch` subcommand."""
    return None
