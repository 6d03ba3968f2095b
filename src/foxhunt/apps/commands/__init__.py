"""One module per `foxhunt` command: `NAME`, `add_parser(sub)` (its argparse sub-parser) and
`run(args) -> int` (the exit code). `COMMANDS` lists them in `foxhunt --help`'s order: a new
command is one module and one line here."""

from foxhunt.apps.commands import demo, fly, ingest, locate, montecarlo, plan, run, sweep, toa, view

COMMANDS = [demo, run, montecarlo, sweep, locate, plan, ingest, fly, toa, view]

__all__ = ["COMMANDS", "demo", "fly", "ingest", "locate", "montecarlo", "plan", "run", "sweep", "toa", "view"]
