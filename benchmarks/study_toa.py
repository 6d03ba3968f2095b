"""TOA study: the delay's error against its bound over SNR (the threshold curve), the sigma's
calibration, GCC plain against PHAT, GCC against the matched filter, and the sub-sample peaks.

Seeded; prints the tables and writes docs/signals_threshold.png (through foxhunt.outputs.plots).

    python benchmarks/study_toa.py [--trials 200] [--out docs]

About two minutes on a shared 2-core machine at the defaults.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from foxhunt.outputs import plots
from foxhunt.signal import correlation, synth, toa
from foxhunt.signal.sigmf_io import Recording, Segment

FS, FC, T0 = 2e6, 433.92e6, 1_450_000_000_000_000_000
LENGTH = 500  # samples of the PN burst
RECORD = 12_000  # samples around one burst
WINDOW = 4096  # GCC window


def mf_trials(snr_db: float, trials: int, rng: np.random.Generator, w: np.ndarray, settings: toa.Settings):
    """(errors [s] of the bursts passed on, their sigmas [s], share passed on) at SNR after integration snr_db."""
    amp = np.sqrt(10 ** (snr_db / 10) / len(w))
    errs, sig = [], []
    for _ in range(trials):
        d = rng.uniform(2000, RECORD - len(w) - 2000)
        x = synth.place(RECORD, w, d, 300.0 / FS, amp * np.exp(2j * np.pi * rng.uniform())) + synth.noise(RECORD, rng)
        rec = Recording(Path("mem"), x.astype(np.complex64), FS, FC, "cf32_le", [Segment(0, RECORD, T0)])
        ms, _ = toa.matched_filter_toas(rec, w, settings, 1)
        if ms:
            m = max(ms, key=lambda m: m.snr)
            errs.append((m.toa_ns - T0) * 1e-9 - d / FS)
            sig.append(m.sigma)
    return np.array(errs), np.array(sig), len(errs) / trials


def gcc_trials(
    snr_db: float,
    trials: int,
    rng: np.random.Generator,
    weighting: str,
    burst: np.ndarray | None = None,
    n: int = WINDOW,
):
    """(errors [s], sigmas [s], SNRs after integration) of GCC between two noisy copies at per-sample
    SNR snr_db: band-limited noise (80 % of the band) over a window of n samples, or `burst` inside it."""
    settings = toa.Settings(weighting=weighting, min_snr_db=-100)
    amp = 10 ** (snr_db / 20)
    pad = 200
    errs, sig, snrs = [], [], []
    for _ in range(trials):
        if burst is None:
            s = synth.band_limited_noise(n + 2 * pad, rng)
        else:
            s = synth.place(n + 2 * pad, burst, pad + (n - len(burst)) // 2)
        d = rng.uniform(-40, 40)
        x1 = amp * s[pad : pad + n] + synth.noise(n, rng)
        xj = amp * synth.place(n + 2 * pad, s, d)[pad : pad + n] + synth.noise(n, rng)
        xj = xj * np.exp(2j * np.pi * 120.0 / FS * np.arange(n))
        tau, var, snr, _ = toa.gcc_pair(x1, xj, 100, int(np.ceil(200.0 * 2 * n / FS)), settings)
        errs.append((tau - d) / FS)
        sig.append(np.sqrt(var) / FS)
        snrs.append(snr)
    return np.array(errs), np.array(sig), np.array(snrs)


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2))) if len(x) else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--out", type=Path, default=Path("docs"))
    a = ap.parse_args()
    rng = np.random.default_rng(20261222)
    w = synth.pn_burst(LENGTH, rng)
    b_rms = correlation.rms_bandwidth(np.abs(np.fft.fft(w, 4 * LENGTH)) ** 2, FS)
    threshold = toa.Settings().min_snr_db

    print(f"Matched filter, PN burst of {LENGTH} samples (B_rms {b_rms / 1e3:.0f} kHz), 300 Hz carrier offset,")
    print(f"{a.trials} trials per SNR; every detection kept (min_snr_db -100) to show the threshold:")
    print("SNR dB | passed | RMSE ns | CRB ns | RMSE/CRB | std(err/sigma)")
    keep_all = toa.Settings(min_snr_db=-100)
    snrs = np.arange(6.0, 37.0, 3.0)
    mf = []
    for snr in snrs:
        e, s, share = mf_trials(snr, a.trials, rng, w, keep_all)
        crb = float(correlation.crb_sigma(b_rms, 10 ** (snr / 10)))
        ratio = float(np.std(e / s)) if len(e) > 2 else float("nan")
        mf.append((rms(e), crb, ratio))
        print(
            f"{snr:6.1f} | {share:6.2f} | {rms(e) * 1e9:7.2f} | {crb * 1e9:6.2f} | {rms(e) / crb:8.2f} | {ratio:6.2f}"
        )
    mf_arr = np.array(mf)

    print("\nGCC on band-limited noise (window 4096 samples, 120 Hz differential Doppler), per-sample SNR:")
    print("(all windows, then those passed on: SNR_eff >= min_snr_db)")
    print(
        "SNR/sample dB | weighting | median SNR_eff dB | RMSE ns | RMS sigma ns | std(err/sigma) | passed | RMSE ns | std(err/sigma)"
    )
    gcc_curve = []
    for snr in (-15.0, -12.0, -10.0, -5.0, 0.0, 10.0, 20.0, 30.0):
        for weighting in toa.GCC_WEIGHTS:
            e, s, se = gcc_trials(snr, a.trials, rng, weighting)
            ratio = float(np.std(e / s))
            eff = 10 * np.log10(np.median(se))
            ok = 10 * np.log10(np.maximum(se, 1e-30)) >= threshold
            r_ok = float(np.std(e[ok] / s[ok])) if ok.sum() > 2 else float("nan")
            print(
                f"{snr:13.1f} | {weighting:9s} | {eff:17.1f} | {rms(e) * 1e9:9.3f} | {rms(s) * 1e9:12.3f} | "
                f"{ratio:14.2f} | {ok.mean():6.2f} | {rms(e[ok]) * 1e9:7.3f} | {r_ok:5.2f}"
            )
            if weighting == "plain":
                gcc_curve.append((eff, rms(e), rms(s), ratio))
    gcc_arr = np.array(gcc_curve)

    print("\nTDOA of one PN burst between two UAVs at the same per-sample SNR: matched filter (each TOA against")
    print("the known burst, TDOA = difference) vs GCC (the two recordings against each other, over the burst's")
    print("1024 samples where it is known, and over a 4096-sample window):")
    print("SNR/sample dB | MF TDOA RMSE ns | GCC 1024 RMSE ns | GCC 4096 RMSE ns")
    for snr in (-10.0, -5.0, 0.0, 10.0):
        e1, _, _ = mf_trials(snr + 10 * np.log10(LENGTH), a.trials, rng, w, keep_all)
        e2, _, _ = mf_trials(snr + 10 * np.log10(LENGTH), a.trials, rng, w, keep_all)
        k = min(len(e1), len(e2))
        tdoa_mf = rms(e1[:k] - e2[:k])
        e, _, _ = gcc_trials(snr, a.trials, rng, "plain", burst=w, n=1024)
        e4, _, _ = gcc_trials(snr, a.trials, rng, "plain", burst=w)
        print(f"{snr:13.1f} | {tdoa_mf * 1e9:15.3f} | {rms(e) * 1e9:16.3f} | {rms(e4) * 1e9:16.3f}")

    print("\nSub-sample peak methods, noiseless PN burst at 200 fractional delays: worst and RMS error [samples]")
    frac = rng.uniform(0, 1, 200)
    for method in correlation.PEAK_METHODS:
        errs = []
        for f in frac:
            x = synth.place(2048, w, 300 + f)
            z = np.fft.fft(x) * np.conj(np.fft.fft(w, 2048))
            errs.append(correlation.refine_peak(z, 300 + round(f), method) - (300 + f))
        errs_a = np.array(errs)
        print(f"{method:9s}: worst {np.max(np.abs(errs_a)):.2e}, RMS {rms(errs_a):.2e}")

    fig = plots.toa_threshold_figure(
        {
            "matched filter": (snrs, mf_arr[:, 0], mf_arr[:, 1], mf_arr[:, 2]),
            "GCC plain": (gcc_arr[:, 0], gcc_arr[:, 1], gcc_arr[:, 2], gcc_arr[:, 3]),
        },
        threshold,
    )
    path = plots.save_figure(fig, a.out / "signals_threshold.png")
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
