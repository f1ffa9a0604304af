"""The ``fsitl`` entry point: one subcommand per tool, each defined in its own module.

Every command module exposes ``configure(parser)`` (adds its arguments) and
``run(args) -> int`` (the exit code). Bad arguments exit 2 (argparse's rule); a command
that finds a bad scenario file also exits 2 with one line per error.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from typing import Protocol, cast

# name -> (module, one-line help). Modules are imported only when their command is parsed,
# so ``fsitl --help`` stays fast and a broken optional tool cannot break the others.
COMMANDS: dict[str, tuple[str, str]] = {
    "validate": ("gcs_tools.cmd_validate", "check scenario files against the schema"),
    "loops": ("fdm.analysis", "analyse the inner PID loops with python-control"),
    "fdm": ("fdm.cli", "run a scenario's aircraft as MAVLink 2 vehicles"),
    "agent": ("agent.cli", "run one formation agent against its vehicle"),
    "run": ("gcs_tools.run", "fly a scenario closed loop: fdm, agents, recorder, report"),
    "record": ("gcs_tools.record", "record the GCS link to a tlog"),
    "monitor": ("gcs_tools.monitor", "live terminal view of every vehicle"),
    "report": ("gcs_tools.report", "metrics of a flight from its tlog"),
    "plot": ("gcs_tools.plot", "PNG figures of a flight from its tlog"),
    "compare": ("gcs_tools.compare", "fly every method over seeded runs: Table 3"),
    "mqtt-bridge": ("gcs_tools.mqtt_bridge", "publish the GCS link's telemetry to MQTT"),
    "bench": ("gcs_tools.bench", "speed and memory benchmarks"),
    "airframe-check": ("gcs_tools.airframe_check", "fsitl's airframe against ArduPlane's"),
}


class CommandModule(Protocol):
    def configure(self, parser: argparse.ArgumentParser) -> None: ...

    def run(self, args: argparse.Namespace) -> int: ...


def _load(name: str) -> CommandModule:
    return cast(CommandModule, importlib.import_module(COMMANDS[name][0]))


def build_parser(selected: str | None) -> tuple[
        argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """The ``fsitl`` parser (only ``selected``'s arguments configured) and its subparsers."""
    parser = argparse.ArgumentParser(
        prog="fsitl",
        description="SITL-style fixed-wing formation simulator and improved-APF agents.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers: dict[str, argparse.ArgumentParser] = {}
    for name, (_module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        subparsers[name] = p
        if name == selected:
            _load(name).configure(p)
    return parser, subparsers


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    selected = next((a for a in args_list if not a.startswith("-")), None)
    if selected not in COMMANDS:
        selected = None
    parser, subparsers = build_parser(selected)
    args, extra = parser.parse_known_args(args_list)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    if extra:
        # argparse would blame these on `fsitl` and print its usage; the command's usage is
        # the one that helps (exits 2).
        subparsers[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        return _load(args.command).run(args)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # `fsitl report ... | head`: the reader left; not an error of ours, and Python's
        # flush at exit would complain again unless stdout is pointed elsewhere.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141


def run_module(name: str, argv: Sequence[str] | None = None) -> int:
    """``python -m fdm`` / ``python -m agent``: the same command without the ``fsitl`` prefix."""
    return main([name, *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
