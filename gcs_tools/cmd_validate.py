"""``fsitl validate``: check scenario files (or shipped scenario names) against the schema.

Interface: ``configure(parser)``, ``run(args) -> int``. Prints ``OK <name>`` for each valid
scenario and ``<file>: <field.path>: <message>`` for each error (on stderr); exit 0 when all
are valid, else 2.
"""

from __future__ import annotations

import argparse

from scenarios.loader import DEFAULT_SCENARIO, load_or_report, shipped_scenarios


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "scenarios",
        nargs="*",
        default=[DEFAULT_SCENARIO],
        metavar="SCENARIO",
        help=f"YAML file or shipped name (default: {DEFAULT_SCENARIO}; shipped: "
        f"{', '.join(shipped_scenarios())})",
    )
    parser.add_argument(
        "--all", action="store_true", help="also validate every shipped scenario"
    )


def run(args: argparse.Namespace) -> int:
    targets: list[str] = list(args.scenarios)
    if getattr(args, "all", False):
        targets += [n for n in shipped_scenarios() if n not in targets]
    failed = False
    for target in targets:
        scenario = load_or_report(target)
        if scenario is None:
            failed = True
            continue
        print(f"OK {target} ({scenario.name}: {len(scenario.drones)} drones, "
              f"{scenario.duration_s:g} s)")
    return 2 if failed else 0
