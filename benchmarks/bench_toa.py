"""Speed of `foxhunt toa`: x real time on one core for 2 MS/s recordings.

Writes two (or --uavs) SigMF recordings of --seconds at 2 MS/s (cf32_le, 433.92 MHz) into a
temporary folder: bursts of a 1000-sample PN waveform every 10 ms in noise (per-sample SNR -5 dB),
and continuous band-limited noise for GCC. Times signal.toa.toa (reading the files included) for
the matched filter (the default carrier-offset bank: one offset at 433.92 MHz for this burst) and
plain GCC (10 ms windows, 9 offsets), and prints seconds of recording per second of compute
(x real time, all UAVs' recordings processed; a one-core machine's figure: FFT workers = 1 and
BLAS threads pinned to 1 before numpy loads): the median over --repeats runs, and their range.

    python benchmarks/bench_toa.py [--seconds 4] [--uavs 2] [--repeats 3] [--frequency 433.92e6]

(--frequency: the centre frequency, hence the carrier offsets searched by default.)
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from foxhunt.signal import sigmf_io, synth, toa

FS, T0 = 2e6, 1_450_000_000_000_000_000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--uavs", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frequency", type=float, default=433.92e6, help="centre frequency [Hz]")
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    n = int(a.seconds * FS)
    w = synth.pn_burst(1000, rng)
    amp = 10 ** (-5 / 20)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        np.save(d / "burst.npy", w)
        bursts, noise = [], []
        s = synth.band_limited_noise(n, rng)
        for u in range(a.uavs):
            x = synth.noise(n, rng).astype(np.complex64)
            for start in range(5000 + 37 * u, n - 2000, 20_000):
                x[start : start + 1000] += (amp * w).astype(np.complex64)
            bursts.append(sigmf_io.write_recording(d / f"mf{u}", x, FS, a.frequency, T0))
            y = (0.5 * np.roll(s, 11 * u) + synth.noise(n, rng)).astype(np.complex64)
            noise.append(sigmf_io.write_recording(d / f"gcc{u}", y, FS, a.frequency, T0))
        print(
            f"{a.uavs} recordings of {a.seconds:g} s at {FS / 1e6:g} MS/s each, {a.frequency / 1e6:g} MHz; "
            f"median of {a.repeats} runs"
        )
        for name, paths, wf in (("matched filter", bursts, d / "burst.npy"), ("GCC (plain)", noise, None)):
            walls, cpus = [], []
            rows = 0
            for _ in range(a.repeats):
                t, c = time.perf_counter(), time.process_time()
                res = toa.toa(paths, wf, toa.Settings())
                walls.append(time.perf_counter() - t)
                cpus.append(time.process_time() - c)
                rows = len(res.rows)
            wall, cpu = float(np.median(walls)), float(np.median(cpus))
            x = a.seconds * a.uavs / np.array(cpus)
            print(
                f"{name:15s}: {rows} TOAs; wall {wall:5.2f} s, CPU {cpu:5.2f} s: per 2 MS/s recording "
                f"{a.seconds * a.uavs / cpu:5.1f} x real time on one core's CPU time (runs {x.min():.1f}-{x.max():.1f}; "
                f"{a.seconds * a.uavs / wall:5.1f} x by the wall clock of this machine as loaded)"
            )


if __name__ == "__main__":
    main()
