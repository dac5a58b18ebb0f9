"""``shipsync``: the command-line front door. Each subcommand lives in its own module.

A subcommand module exposes ``add_arguments(parser)`` and ``run(args) -> int``; it is imported only when
its command is used, so ``shipsync --help`` stays fast and a missing optional dependency only affects
the command that needs it.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable

from shipsync.errors import UserError

COMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("shipsync.services.sim", "run a scenario in one process, as fast as it goes"),
    "up": ("shipsync.services.up", "start every service as its own process over Zenoh"),
    "info": ("shipsync.services.logtools", "summarize an MCAP recording"),
    "recover": ("shipsync.services.logtools", "salvage an MCAP file whose writer was killed"),
    "replay": ("shipsync.services.replay", "republish a recording on the bus, or re-run services against it"),
    "view": ("shipsync.viewer.view", "show a recording in Rerun"),
    "scenarios": ("shipsync.services.scenarios", "list the scenarios shipped with shipsync"),
    "fmu": ("shipsync.services.fmu", "export nodes as FMI 2.0 FMUs and systems of them for OSP"),
    "campaign": ("shipsync.services.campaign", "run a campaign of many runs on a Dask cluster, report, rerun one"),
    "capability": ("shipsync.services.capability", "station-keeping capability polar (current, wind or Hs)"),
}


CliError = UserError  # commands raise this (or a subclass, such as ScenarioError) for user errors


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # Build only the parser for the command asked for, so one broken command cannot break the others.
    if argv and argv[0] in COMMANDS:
        module, help_text = COMMANDS[argv[0]]
        parser = argparse.ArgumentParser(prog=f"shipsync {argv[0]}", description=help_text)
        mod = importlib.import_module(module)
        # a module of several commands names its functions after each (add_info_arguments, run_info)
        add: Callable[[argparse.ArgumentParser], None] = (getattr(mod, f"add_{argv[0]}_arguments", None)
                                                          or mod.add_arguments)
        add(parser)
        args = parser.parse_args(argv[1:])
        runner: Callable[[argparse.Namespace], int | None] = getattr(mod, f"run_{argv[0]}", None) or mod.run
    else:
        from shipsync import __version__

        parser = argparse.ArgumentParser(prog="shipsync", description=__doc__.splitlines()[0])
        parser.add_argument("--version", action="version", version=f"shipsync {__version__}")
        sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
        for name, (_, help_text) in COMMANDS.items():
            sub.add_parser(name, help=help_text, add_help=False)
        parser.parse_args(argv)
        return 2
    try:
        return int(runner(args) or 0)
    except CliError as exc:
        print(f"shipsync {argv[0]}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `shipsync info RUN.mcap | head`: the reader left, nothing to report
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
