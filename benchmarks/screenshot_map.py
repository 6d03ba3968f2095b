"""The map's screenshot in the documentation (docs/map_view.png): a live `foxhunt fly --map`.

Flies the test suite's small scenario (tests/_mavsim.py's vehicles and TOA feeder, as
tests/test_fly.py's Flight does, dt 0.2 s) with a no-fly circle, opens the live page in headless
Chromium (tests/_browser.py) and saves it once the flight has gone STEPS steps. About 30 s.

    python benchmarks/screenshot_map.py [--out docs/map_view.png]
"""

from __future__ import annotations

import argparse
import socket
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from _browser import Browser
from test_fly import Flight

STEPS = 60  # the step the screenshot shows (of 0.2 s: 12 s into the flight)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "map_view.png")
    args = p.parse_args()
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        f = Flight(Path(tmp), dt=0.2, duration=30.0, args=("--map", str(port)))
        try:
            deadline = time.monotonic() + 120
            while True:  # the map is served before the vehicles answer
                with socket.socket() as s:
                    if s.connect_ex(("127.0.0.1", port)) == 0:
                        break
                if time.monotonic() > deadline or f.proc.poll() is not None:
                    raise SystemExit("fly never served its map")
                time.sleep(0.05)
            with Browser(1280, 800) as b:
                b.open(f"http://127.0.0.1:{port}/")
                b.wait_for(f"+(document.body.dataset.steps || 0) > {STEPS}")
                b.screenshot(args.out)
        finally:
            f.stop()
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
