"""Argument types shared by the command-line shells (argparse turns ArgumentTypeError into exit code 2)."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def nonneg(what: str = "a number", *, finite: bool = True, hint: str = "") -> Callable[[str], float]:
    """An argparse ``type`` for a number ≥ 0 (finite unless ``finite=False``); errors name the text."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: not {what}") from None
        if not v >= 0 or (finite and not math.isfinite(v)):
            bound = "a finite number ≥ 0" if finite else "≥ 0"
            raise argparse.ArgumentTypeError(f"{text!r}: must be {bound}{hint}")
        return v

    return parse


def _node_option(text: str) -> str:
    from shipsync.config.scenario import parse_node_option
    from shipsync.errors import ScenarioError

    try:
        parse_node_option(text)
    except ScenarioError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_node_argument(parser: argparse.ArgumentParser) -> None:
    """``--node NAME=USE`` (repeatable): another implementation for a node or role of the graph."""
    parser.add_argument("--node", action="append", default=[], type=_node_option, metavar="NAME=USE",
                        help="run NAME (a node such as controller or plant-supply, or a role such as plant) "
                             "with USE: package.module:Class, an installed plug-in's name, or builtin "
                             "(repeatable; over the scenario's [nodes]; see docs/NODES.md)")


def port(text: str) -> int:
    """An argparse ``type`` for a TCP port, 1–65535."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"{v} is not within 1-65535")
    return v


def foxglove_rate(text: str) -> float:
    """An argparse ``type`` for ``--foxglove-hz``: 0 (no Foxglove display channels) or 0.01–1000 Hz."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (v == 0.0 or 0.01 <= v <= 1000.0):
        raise argparse.ArgumentTypeError(f"{v:g}: must be 0 (none) or within 0.01-1000 Hz")
    return v
