"""foxhunt view: serve the map of an output folder on localhost (apps.map_server)."""

from __future__ import annotations

import argparse
import errno
import sys
from pathlib import Path

from foxhunt.apps import arguments, map_server
from foxhunt.outputs import map_records

NAME = "view"
DEFAULT_PORT = 8765


def add_map_options(p: argparse.ArgumentParser) -> None:
    """--host and --tiles, shared by view and fly --map."""
    p.add_argument(
        "--host",
        default="127.0.0.1",
        metavar="ADDR",
        help="the address to serve on (default: %(default)s, this machine only; 0.0.0.0 lets the "
        "network in: the page has no password)",
    )
    p.add_argument(
        "--tiles",
        metavar="URL-TEMPLATE",
        help="draw map tiles under the records from this Web Mercator tile URL template, with {z}, {x} "
        "and {y}, e.g. http://localhost:8080/tile/{z}/{x}/{y}.png (needs an origin; fetched by the "
        "browser, not by foxhunt) (default: none: a metric grid east/north of the origin)",
    )


def port_number(text: str) -> int:
    return arguments.int_at_least(0, 65535)(text)


def add_parser(sub) -> argparse.ArgumentParser:
    v = sub.add_parser(
        NAME,
        help="serve a map of a folder that run, montecarlo, locate or fly wrote, in the browser",
        description="Serve, on http://127.0.0.1:PORT/, a map of DIR for a web browser: the UAVs' tracks, "
        "the estimate over time with its 95 % error ellipse, the hyperbolas of the last emission, the "
        "targets sent (fly), the no-fly circles and the area, the events, and a time slider to replay. DIR "
        "is a folder that `run`, `montecarlo` (its run 0, simulated again from summary.json), `locate` or "
        "`fly` wrote (a flight still being written is followed as it grows). Everything the page needs "
        "ships with foxhunt: it works offline. Only the page and the records built from DIR are served; "
        "any other request gets 404. Ctrl-C or SIGTERM stops it. See docs/map.md.",
    )
    v.add_argument("folder", type=Path, metavar="DIR", help="the output folder")
    v.add_argument(
        "--port",
        type=port_number,
        default=DEFAULT_PORT,
        metavar="P",
        help="TCP port, 0 for any free one (default: %(default)s)",
    )
    add_map_options(v)
    v.add_argument(
        "--config",
        metavar="LABEL",
        help="montecarlo: the configuration shown first, e.g. gradient-D (default: the first in summary.json)",
    )
    v.add_argument(
        "--scenario",
        metavar="SCENARIO",
        help="fly: the flight's scenario when DIR has no scenario.json (flights recorded by an older fly)",
    )
    return v


def open_server(folder: Path, args, live: bool = False) -> map_server.MapServer:
    """The server of folder on args.host:args.port; a port in use or a bad address is a RecordsError."""
    try:
        return map_server.MapServer(
            folder,
            args.host,
            args.port if not live else args.map,
            live=live,
            tiles=args.tiles,
            config=getattr(args, "config", None),
            scenario=getattr(args, "scenario", None) if not live else None,
        )
    except OSError as exc:
        port = args.map if live else args.port
        if exc.errno == errno.EADDRINUSE:
            raise map_records.RecordsError(f"port {port} on {args.host} is in use (choose another)") from None
        raise map_records.RecordsError(f"cannot serve on {args.host} port {port}: {exc.strerror or exc}") from None


def run(args) -> int:
    folder: Path = args.folder
    records = map_records.read_folder(folder, args.config, args.scenario)  # a bad folder: exit 2 before serving
    if args.config is not None and records.get("configs") is not None and args.config not in records["configs"]:
        raise map_records.RecordsError(
            f"{folder}: no configuration {args.config!r} (there are: {', '.join(records['configs'])})"
        )
    server = open_server(folder, args)
    server.start()
    print(
        f"foxhunt view: the {records['kind']} records of {folder} on {server.url} (Ctrl-C stops)",
        file=sys.stderr,
        flush=True,
    )
    try:
        server.wait()
    finally:
        server.close()
    return 0
