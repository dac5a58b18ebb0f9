"""``shipsync fmu``: nodes as FMI 2.0 co-simulation FMUs, and systems of them for OSP (docs/FMI.md).

- ``shipsync fmu export NODE --scenario S -o NODE.fmu``: one node (plant-main, plant-supply, sensor-main,
  sensor-supply, observer, controller, helm) as an FMU;
- ``shipsync fmu system S -o DIR``: every node's FMU and ``DIR/OspSystemStructure.xml`` wiring them as the
  dataflow graph, and the same as SSP (``DIR/SystemStructure.ssd``);
- ``shipsync fmu run DIR --scenario S [--ssp]``: that system in libcosim (libcosimpy), with ``shipsync sim``'s
  metrics.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from shipsync.config.scenario import load_scenario
from shipsync.errors import UserError


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="fmu_command", required=True)
    e = sub.add_parser("export", help="one node as an FMI 2.0 co-simulation FMU")
    e.add_argument("node", help="plant-main, plant-supply, sensor-main, sensor-supply, observer, controller or helm")
    e.add_argument("--scenario", default="paper", help="a shipped scenario's name or a TOML file (default: paper)")
    e.add_argument("-o", "--out", type=Path, help="the FMU file (default: NODE.fmu)")
    s = sub.add_parser("system", help="every node's FMU, and an OspSystemStructure.xml and SSP SystemStructure.ssd "
                                      "connecting them")
    s.add_argument("scenario", help="a shipped scenario's name or a TOML file")
    s.add_argument("-o", "--out", type=Path, required=True, help="output folder")
    r = sub.add_parser("run", help="run a system written by `shipsync fmu system` in libcosim")
    r.add_argument("folder", type=Path)
    r.add_argument("--scenario", default="paper", help="the scenario it was exported from (for the metrics)")
    r.add_argument("--ssp", action="store_true",
                   help="load SystemStructure.ssd (SSP) instead of OspSystemStructure.xml")
    for q in (e, s, r):
        q.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
        q.add_argument("--seed", type=int, help="random seed (default: the scenario's)")


def run(args: argparse.Namespace) -> int:
    sc = load_scenario(args.scenario).with_overrides(duration_s=args.duration, seed=args.seed)
    try:
        if args.fmu_command == "export":
            from shipsync.fmi.export import export_fmu, node_for

            node = node_for(args.node)
            print(export_fmu(sc, node, args.out or Path(f"{node}.fmu")))
        elif args.fmu_command == "system":
            from shipsync.fmi.export import export_system

            print(export_system(sc, args.out))
        else:
            from shipsync.fmi.osp import run_system

            print(json.dumps(run_system(sc, args.folder, ssp=args.ssp), indent=2))
    except ImportError as exc:
        raise UserError(f"shipsync fmu needs the fmi extra (pip install 'shipsync[fmi]'): {exc}") from None
    return 0
