"""Command line: foxhunt demo | run | montecarlo (SPEC section 6) | sweep (studies) | locate | plan | ingest
| fly (flight data) | toa (signals) | view (the map).

Each command is a module of apps.commands (its parser and its run); this module builds the parser
from `commands.COMMANDS`, runs the chosen command and turns errors into exit codes: 0 success, 2 bad
usage or input (one line on stderr naming the problem, no traceback), 130 interrupted.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from foxhunt import __version__
from foxhunt.apps.arguments import Parser
from foxhunt.apps.commands import COMMANDS
from foxhunt.flight import fly
from foxhunt.flight.flightlog import LogError
from foxhunt.outputs import files, map_records
from foxhunt.scenario import BUILTIN, ScenarioError

# The errors of bad input: one line "foxhunt: error: ...", exit code 2.
INPUT_ERRORS = (
    ScenarioError,
    LogError,
    files.MissingDependency,
    files.OutputInUse,
    fly.FlyError,
    map_records.RecordsError,
)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(
        prog="foxhunt",
        description="Find a radio emitter with UAVs: TDOA extended Kalman filter and D/A/E-optimal path planning.",
        epilog=f"SCENARIO is a TOML file (every key: the documentation's page docs/reference/scenario.md) "
        f"or a built-in name: {', '.join(BUILTIN)}.",
    )
    p.add_argument("--version", action="version", version=f"foxhunt {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser, metavar="COMMAND")
    for command in COMMANDS:
        command.add_parser(sub)
    return p


def _terminated(signum, frame):
    raise KeyboardInterrupt  # so that SIGTERM unwinds like Ctrl-C: the temporary files go, exit 130


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    run = {command.NAME: command.run for command in COMMANDS}[args.command]
    in_main = threading.current_thread() is threading.main_thread()  # signal handlers only there
    previous = signal.signal(signal.SIGTERM, _terminated) if in_main else None
    try:
        return run(args)
    except INPUT_ERRORS as exc:
        print(f"foxhunt: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"foxhunt: error: cannot write output: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("foxhunt: interrupted", file=sys.stderr)
        return 130
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
