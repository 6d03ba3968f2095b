"""foxhunt toa: one SigMF recording per UAV -> TOAs with their own sigmas (signal.toa)."""

from __future__ import annotations

import argparse
from pathlib import Path

from foxhunt.apps import arguments
from foxhunt.outputs import files, writers
from foxhunt.signal import correlation
from foxhunt.signal import toa as signal_toa

NAME = "toa"
OUTPUTS = ["toa.csv", "toa.json"]
_DEFAULTS = signal_toa.Settings()


def add_parser(sub) -> argparse.ArgumentParser:
    g = sub.add_parser(
        NAME,
        help="SigMF IQ recordings (one per UAV) -> the TOA file (gps_time, uav, toa, sigma_toa, snr_db)",
        description="Write DIR/toa.csv (header gps_time,uav,toa,sigma_toa,snr_db: gps_time and toa in GPS seconds "
        "since 1980-01-06 as decimal text to the ns, sigma_toa [s] per row, snr_db the SNR after integration) and "
        "DIR/toa.json (the recordings, the method, the settings, the counts and what was dropped and why) from one "
        "SigMF recording per UAV, UAV 1 first (a capture's core:datetime is the UTC time of its core:sample_start; "
        "complex datatypes such as cf32_le and ci16_le). With --waveform (the emitter's burst as complex baseband "
        "samples, .npy or SigMF): a matched filter per UAV over a bank of carrier offsets, every burst above a CFAR "
        "threshold, its TOA the arrival time of the waveform's first sample. Without: the generalized "
        "cross-correlation of each UAV against UAV 1 over windows of UAV 1's recording, searched over the "
        "differential Doppler, TOAs relative to UAV 1's. Measurements below --min-snr-db are ambiguous and left "
        "out (counted in toa.json). Feed toa.csv to foxhunt ingest --time-base gps. Needs pip install "
        "'foxhunt[signal]'. See docs/signals.md.",
    )
    g.add_argument(
        "recordings", nargs="+", type=Path, metavar="REC.sigmf-meta", help="one recording per UAV, UAV 1 first"
    )
    g.add_argument("--waveform", type=Path, metavar="FILE", help="the emitter's burst (.npy complex, or .sigmf-meta)")
    g.add_argument(
        "--min-snr-db",
        type=arguments.float_where(lambda v: -50 <= v <= 100, "in [-50, 100] dB"),
        default=_DEFAULTS.min_snr_db,
        metavar="DB",
        help="the SNR after integration below which a peak is ambiguous and left out (default: %(default)s)",
    )
    g.add_argument(
        "--pfa",
        type=arguments.float_where(lambda v: 0 < v < 1, "in (0, 1)"),
        default=_DEFAULTS.pfa,
        help="matched filter: false alarms allowed per recording (default: %(default)s)",
    )
    g.add_argument(
        "--max-offset",
        type=arguments.float_where(lambda v: 0 <= v <= 1e6, "in [0, 1e6] Hz"),
        metavar="HZ",
        help="the carrier offset searched, +- HZ (default: two UAVs at 60 m/s head on, 2 x 60 / c x the "
        "centre frequency; give the emitter's oscillator error on top for --waveform)",
    )
    g.add_argument(
        "--max-spread",
        type=arguments.float_where(lambda v: 0 < v <= 1, "in (0, 1] s"),
        default=_DEFAULTS.max_spread,
        metavar="S",
        help="the largest TOA difference of one emission between UAVs (default: %(default)s s, 30 km of light)",
    )
    g.add_argument(
        "--window",
        type=arguments.float_where(lambda v: 0 < v <= 10, "in (0, 10] s"),
        default=_DEFAULTS.window,
        metavar="S",
        help="GCC: the correlation window (default: %(default)s s)",
    )
    g.add_argument(
        "--weighting",
        choices=signal_toa.GCC_WEIGHTS,
        default=_DEFAULTS.weighting,
        help="GCC: how the integer lag is picked, by plain cross-correlation or PHAT (whitened: its sharper "
        "peak resolves echoes); the fraction of a sample and sigma_toa are plain's either way, calibrated "
        "(docs/signals.md) (default: %(default)s)",
    )
    g.add_argument(
        "--peak",
        choices=correlation.PEAK_METHODS,
        default=_DEFAULTS.peak,
        help="the sub-sample peak: band-limited (sinc), parabolic or upsampled FFT (default: %(default)s)",
    )
    g.add_argument(
        "--out", type=Path, default=Path("foxhunt-toa"), metavar="DIR", help="output folder (default: %(default)s)"
    )
    return g


def run(args) -> int:
    files.check_folder(args.out)  # before reading anything
    settings = signal_toa.Settings(
        min_snr_db=args.min_snr_db,
        pfa=args.pfa,
        max_offset=args.max_offset,
        max_spread=args.max_spread,
        window=args.window,
        weighting=args.weighting,
        peak=args.peak,
    )
    report = signal_toa.report(args.recordings, args.waveform, settings)
    out: Path = args.out
    with files.staged_folder(out) as stage:  # both files or none
        writers.write(stage.dir, report, OUTPUTS)
    s = report.summary
    dropped = ", ".join(f"{n} {why}" for why, n in s["dropped"].items())
    print(
        f"{s['method']['name']}: {s['rows']} TOAs in {s['emissions']} emissions from {len(args.recordings)} "
        f"recordings{'; dropped: ' + dropped if dropped else ''} -> {out}/toa.csv, toa.json"
    )
    return 0
