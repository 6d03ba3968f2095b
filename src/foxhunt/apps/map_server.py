"""The map's web server (`foxhunt view DIR`, `foxhunt fly ... --map PORT`).

A stdlib ThreadingHTTPServer on 127.0.0.1 (unless told another host) that answers exactly these
paths, and 404 to anything else (other paths, `..`, encoded or absolute forms, other methods):

- `/` (and `/index.html`), `/map.js`, `/map.css`: the page, shipped in the package
  (foxhunt/apps/map_page/; nothing from the net: it draws with plain JavaScript on SVG);
- `/records.json[?config=LABEL]`: the folder's records (outputs.map_records.read_folder) plus
  `live`, `ended`, `message`, `version` and `tiles` (the --tiles URL template or null);
- `/status.json`: {version, live, ended, message}: the page polls it (live, twice a second) and
  fetches the records again when `version` changes, so it follows a flight without a reload.

`version` changes when `notify()` is called (fly, after each step) or when the folder's files
change (a `view` of a flight still being written). Files are read only through map_records,
never served as they are: only the JSON built from them leaves the server.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from foxhunt.outputs import map_records

ASSETS = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/map.js": ("map.js", "text/javascript; charset=utf-8"),
    "/map.css": ("map.css", "text/css; charset=utf-8"),
}
WATCHED = ("decisions.jsonl", "log.csv", "scenario.json", "trajectory.csv", "summary.json", "locate.json")
HANDLER_TIMEOUT = 10.0  # s, per socket operation of a request
LINGER = 5.0  # s: after a live flight ends, how long the server waits for open pages to see it


def asset(name: str) -> bytes:
    """A file of the page (map_page/NAME) as shipped in the package."""
    return resources.files("foxhunt.apps").joinpath("map_page", name).read_bytes()


class MapServer:
    """Serves the map of `folder` on host:port (0: any free port) from a thread.

    live: a flight being written (fly --map): the folder may not hold a flight yet, and
    finish(message) tells the pages it ended. config: the montecarlo configuration shown first;
    scenario: a fly folder's scenario when it has no scenario.json; tiles: a tile URL template
    ({z}, {x}, {y}) or None for the metric grid. Raises OSError when the port cannot be bound.
    """

    def __init__(
        self,
        folder: Path,
        host: str = "127.0.0.1",
        port: int = 0,
        live: bool = False,
        tiles: str | None = None,
        config: str | None = None,
        scenario: str | None = None,
    ):
        self.folder, self.live, self.tiles, self.config, self.scenario = folder, live, tiles, config, scenario
        self.ended, self.message = False, ""
        self._lock = threading.Lock()
        self._version = 0
        self._signature: tuple = ()
        self._cache: dict[str | None, tuple[tuple, dict]] = {}
        self._flight: map_records.FlightRecords | None = None  # a fly folder's, read as it grows
        self._reading = threading.Lock()  # one request reads the folder at a time
        self._last_poll = 0.0  # time.monotonic() of the last /status.json
        self._ended_seen = False
        server_class = _ServerV6 if ":" in host else ThreadingHTTPServer  # ::1, an IPv6 address
        self._httpd = server_class((host, port), _handler(self))
        # server_close() waits for the requests being answered: the last answer, "ended", reaches the
        # page before fly exits (a request is short: the handler's socket times out, HANDLER_TIMEOUT)
        self._httpd.daemon_threads = False
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host, port = str(self._httpd.server_address[0]), self._httpd.server_address[1]
        shown = f"[{host}]" if ":" in host else host
        return f"http://{shown}:{port}/"

    def start(self) -> MapServer:
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="foxhunt-map", daemon=True)
        self._thread.start()
        return self

    def wait(self) -> None:
        """Until close() (or Ctrl-C / SIGTERM, which the caller turns into close())."""
        while self._thread is not None and self._thread.is_alive():
            self._thread.join(0.5)

    def close(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()

    def notify(self) -> None:
        """The folder changed (fly: a step was written)."""
        with self._lock:
            self._version += 1

    def finish(self, message: str) -> None:
        """The flight ended: the pages say so (message: how); waits up to LINGER s for a page
        that polls to see it before the caller closes the server."""
        with self._lock:
            self.ended, self.message = True, message
            self._version += 1
            self._ended_seen = False
        deadline = time.monotonic() + LINGER
        while time.monotonic() < deadline:
            with self._lock:
                if self._ended_seen or time.monotonic() - self._last_poll > 3 * LINGER:
                    return
            time.sleep(0.05)

    # -- what the handler answers --------------------------------------------------------
    def _files_signature(self) -> tuple:
        """(name, size, mtime) of the files the records come from: a change is a new version."""
        out: list[tuple[str, int | None, int | None]] = []
        for name in WATCHED:
            try:
                st = (self.folder / name).stat()
                out.append((name, st.st_size, st.st_mtime_ns))
            except OSError:
                out.append((name, None, None))
        return tuple(out)

    def status(self) -> dict[str, Any]:
        sig = self._files_signature()
        with self._lock:
            if sig != self._signature:
                self._signature = sig
                self._version += 1
            self._last_poll = time.monotonic()
            return {"version": self._version, "live": self.live, "ended": self.ended, "message": self.message}

    def answered(self, obj: dict) -> None:
        """A records answer was written whole to a page (the handler's cue): one that says the
        flight ended lets finish() return (the page has the last steps and says so)."""
        if obj.get("ended"):
            with self._lock:
                self._ended_seen = True

    def records(self, config: str | None) -> dict[str, Any]:
        status = self.status()
        key = config or self.config
        with self._lock:
            cached = self._cache.get(key)
        if cached is not None and cached[0] == self._signature:
            rec = cached[1]
        else:
            with self._reading:
                try:
                    rec = self._read(key)
                except map_records.RecordsError as exc:
                    if not self.live:
                        raise
                    rec = {"kind": "fly", "title": f"flight {self.folder.name}", "steps": [], "waiting": str(exc)}
            with self._lock:
                self._cache[key] = (self._signature, rec)
        return {**rec, **status, "tiles": self.tiles}

    def _read(self, config: str | None) -> dict[str, Any]:
        if self.live or map_records.kind_of(self.folder) == "fly":
            if self._flight is None:
                self._flight = map_records.FlightRecords(self.folder, self.scenario)
            return self._flight.read()
        return map_records.read_folder(self.folder, config, self.scenario)


class _ServerV6(ThreadingHTTPServer):
    address_family = socket.AF_INET6


def _handler(server: MapServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        server_version = "foxhunt-map"
        timeout = HANDLER_TIMEOUT  # s: a page that stops reading cannot hold the server open
        sys_version = ""

        def log_message(self, format: str, *args: Any) -> None:
            pass  # silent: the operator's terminal shows fly's status lines, not requests

        def _send(self, code: int, body: bytes, ctype: str, head: bool = False) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Content-Type-Options", "nosniff")
            self.end_headers()
            if not head:
                self.wfile.write(body)

        def _not_found(self, head: bool = False) -> None:
            self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain; charset=utf-8", head)

        def _answer(self, head: bool) -> None:
            # The raw path, not unquoted: only these exact strings are known, so %2e%2e, //, ..
            # or an absolute path can never name a file.
            parts = urlsplit(self.path)
            if parts.scheme or parts.netloc or not self.path.startswith("/"):
                return self._not_found(head)
            path = parts.path
            if path in ASSETS:  # the page's own query (?step=K, ?config=LABEL) is for its script
                name, ctype = ASSETS[path]
                return self._send(HTTPStatus.OK, asset(name), ctype, head)
            if path == "/status.json" and not parts.query:
                return self._json(server.status(), head)
            if path == "/records.json":
                query = parse_qs(parts.query)
                if set(query) - {"config"}:
                    return self._not_found(head)
                try:
                    rec = server.records(query.get("config", [None])[0])
                except map_records.RecordsError as exc:
                    return self._json({"error": str(exc)}, head, HTTPStatus.INTERNAL_SERVER_ERROR)
                return self._json(rec, head, records=True)
            return self._not_found(head)

        def _json(self, obj: Any, head: bool, code: int = HTTPStatus.OK, records: bool = False) -> None:
            body = json.dumps(obj, allow_nan=False).encode()
            self._send(code, body, "application/json", head)
            if records:
                self.wfile.flush()
                server.answered(obj)

        def do_GET(self) -> None:
            self._answer(head=False)

        def do_HEAD(self) -> None:
            self._answer(head=True)

        def _refuse(self) -> None:
            self._not_found()

        do_POST = do_PUT = do_DELETE = do_PATCH = do_OPTIONS = _refuse

    return Handler
