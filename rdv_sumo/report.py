"""Placeholder: `rdv-sumo report` is being built."""

from __future__ import annotations

import argparse


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register the `report` subcommand."""
    return None
