"""`foxhunt locate` with a modelled GNSS bias: the bias states against the bias folded into R as white noise.

Seeded simulated 100 s flights of tests/test_locate_error_models.py (the default scenario's UAV track,
the prior near the truth), their fixes off by a Gauss-Markov bias (10 m, tau 60 s) plus 2 m of white
error per axis, located with the bias scenario twice: with the bias states (what `locate --scenario`
does) and without them (the bias's variance folded into R, independent from emission to emission: the
filter `locate` had before). Prints each flight's NEES and the mean NEES / 2 (1 for a consistent filter).

    python benchmarks/study_locate_bias.py [--flights 8]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

import test_locate_error_models as cell  # the test's flight, rows and locate call
from _flight import SimulatedFlight, write_log


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=int, default=8)
    args = ap.parse_args()
    d = Path(tempfile.mkdtemp())
    (d / "track").mkdir()
    flight = SimulatedFlight(d / "track", cell.BASE)
    scenario = d / "bias.toml"
    scenario.write_text(cell.KEYS["bias"], encoding="utf-8")
    for states in (True, False):
        nees = []
        for seed in range(args.flights):
            log = write_log(d / f"bias{seed}.csv", cell.log_rows(flight, "bias", seed), cell.HEADER)
            mean, cov = cell.located(log, scenario, bias_states=states)
            e = mean - cell.TRUTH
            nees.append(float(e @ np.linalg.solve(cov, e)))
        name = "bias states" if states else "folded into R (white)"
        print(f"{name:22s} NEES per flight {' '.join(f'{x:.2f}' for x in nees)}; mean NEES / 2 {np.mean(nees) / 2:.2f}")


if __name__ == "__main__":
    main()
