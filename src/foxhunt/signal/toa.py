"""Times of arrival from one recording per UAV, each with its own sigma (`foxhunt toa`).

Two methods:

- matched filter (a waveform given): every burst of each UAV's recording detected above a CFAR
  threshold (signal.detection), its lag refined to a fraction of a sample (band-limited peak), its
  carrier offset estimated, and its TOA the arrival time of the waveform's first sample (absolute GPS
  time). sigma = the Cramér-Rao sigma of the waveform's RMS bandwidth at the burst's own SNR. Bursts
  of the UAVs within max_spread of each other are one emission.
- generalized cross-correlation (no waveform): each UAV's recording against UAV 1's over the same
  windows of UAV 1's recording, searched over carrier offsets (the differential Doppler), the
  delay refined; UAV 1's TOA is the window's centre, UAV j's that plus the delay (TOAs relative to
  UAV 1's). sigma from the window's own spectra (correlation.gcc_variance), UAV 1's row 0 (the
  pair's whole error is in UAV j's row).

A measurement whose SNR after integration is below min_snr_db (where the peak may be a sidelobe or
a noise peak: the errors leave the bound) is flagged and left out, and counted.
"""

from __future__ import annotations

import functools
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import scipy.fft

from foxhunt.flight import gpstime
from foxhunt.signal import correlation, detection
from foxhunt.signal.sigmf_io import Recording, RecordingError, read_recording, read_waveform

C = 299_792_458.0
MAX_UAV_SPEED = 60.0  # m/s: the fastest UAV the default carrier-offset search covers
COLUMNS = ("gps_time", "uav", "toa", "sigma_toa", "snr_db")
GCC_WEIGHTS = ("plain", "phat")


@dataclass(frozen=True)
class Settings:
    """What `foxhunt toa` does (defaults chosen by measurement in docs/signals.md)."""

    min_snr_db: float = 15.0  # SNR after integration below which a peak is ambiguous: left out
    pfa: float = 1e-3  # false alarms per recording (matched filter)
    max_offset: float | None = None  # Hz, carrier offset searched; None: two UAVs at MAX_UAV_SPEED head on
    max_spread: float = 1e-4  # s: TOAs of one emission at the UAVs lie within this (30 km of light)
    window: float = 0.01  # s, GCC window
    weighting: str = "plain"  # GCC: plain or phat (phat: the whitened correlation picks the integer lag; the fraction and its sigma are plain's)
    peak: str = "sinc"  # sub-sample peak: sinc, parabolic, upsample
    smooth_bins: int = 31  # GCC: bins averaged in the per-bin power estimates of the sigma

    def offset_for(self, frequency: float) -> float:
        return float(self.max_offset) if self.max_offset is not None else 2 * MAX_UAV_SPEED * abs(frequency) / C


@dataclass
class Measurement:
    """One TOA: uav (1-based), toa_ns the GPS time [ns], sigma [s], snr (linear, after integration),
    offset [Hz] the carrier offset found, group the emission (burst or window) it belongs to."""

    uav: int
    toa_ns: int
    sigma: float
    snr: float
    offset: float = 0.0
    group: int = -1


@dataclass
class ToaResult:
    rows: list[tuple[int, Measurement]]  # (emission gps_time [ns], measurement), emission by emission
    method: str
    dropped: Counter = field(default_factory=Counter)  # why -> count
    detections: list[int] = field(default_factory=list)  # per UAV
    details: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------- checks


def check_recordings(recs: Sequence[Recording]) -> None:
    """Same sample rate and centre frequency, and every recording overlapping UAV 1's in time."""
    first = recs[0]
    for r in recs[1:]:
        if r.sample_rate != first.sample_rate:
            raise RecordingError(
                f"{r.path}: sample rate {r.sample_rate:g} Hz, UAV 1's ({first.path}) is {first.sample_rate:g} Hz"
            )
        if r.frequency != first.frequency:
            raise RecordingError(
                f"{r.path}: centre frequency {r.frequency:g} Hz, UAV 1's ({first.path}) is {first.frequency:g} Hz"
            )
    for r in recs[1:]:
        if not any(_overlap_ns(a, b, first, r) > 0 for a in first.segments for b in r.segments):
            raise RecordingError(f"{r.path}: overlaps UAV 1's recording ({first.path}) nowhere in time")


def _overlap_ns(a, b, ra: Recording, rb: Recording) -> int:
    a_end = a.gps_ns + round(a.count / ra.sample_rate * 1e9)
    b_end = b.gps_ns + round(b.count / rb.sample_rate * 1e9)
    return min(a_end, b_end) - max(a.gps_ns, b.gps_ns)


# --------------------------------------------------------------------------- matched filter


def matched_filter_toas(rec: Recording, waveform: np.ndarray, settings: Settings, uav: int) -> tuple[list, Counter]:
    """The bursts of one recording: (measurements, dropped counts)."""
    fs = rec.sample_rate
    length = len(waveform)
    bank = detection.offsets(settings.offset_for(rec.frequency), length, fs)
    b_rms = correlation.rms_bandwidth(np.abs(np.fft.fft(waveform, 4 * length)) ** 2, fs)
    dropped: Counter = Counter()
    out: list[Measurement] = []
    for seg in rec.segments:
        if seg.count < length:
            raise RecordingError(
                f"{rec.path}: the waveform ({length} samples) is longer than the recording's capture "
                f"at sample {seg.start} ({seg.count} samples)"
            )
        x = rec.samples[seg.start : seg.start + seg.count]
        best, which, zero = detection.matched_filter_bank(x, waveform, bank, fs)
        eta = detection.threshold_factor(len(best), len(bank), settings.pfa)
        level = detection.noise_level(zero)
        found = detection.peaks(best, eta * level, length)
        # again without the lags within a burst's length of a detection: at a high SNR a burst's
        # sidelobes (E^2 / L) lift the median and the level, hence every sigma (10 % at 36 dB, L = 500)
        quiet = np.ones(len(zero), dtype=bool)
        for p in found:
            quiet[max(0, p - length) : p + length + 1] = False
        if quiet.sum() >= 1000:
            level = detection.noise_level(zero[quiet])
            found = detection.peaks(best, eta * level, length)
        batch = max(1, (1 << 19) // length)  # bursts refined at once: (batch, 8 L) spectra, some 64 MB
        for i in range(0, len(found), batch):
            pk = found[i : i + batch]
            tau, snr, off = refine_bursts(x, waveform, pk, bank[which[pk]], fs, level, settings.peak)
            weak = 10 * np.log10(np.maximum(snr, 1e-30)) < settings.min_snr_db
            if weak.any():
                dropped["ambiguous (below min_snr_db)"] += int(weak.sum())
            sigma = correlation.crb_sigma(b_rms, snr)
            for t, s_, q, f in zip(tau[~weak], sigma[~weak], snr[~weak], off[~weak]):
                out.append(Measurement(uav, seg.gps_ns + round(float(t) / fs * 1e9), float(s_), float(q), float(f)))
    return out, dropped


def refine_bursts(
    x: np.ndarray, s: np.ndarray, peaks: np.ndarray, offsets_hz: np.ndarray, fs: float, level: float, peak: str = "sinc"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The D bursts detected at integer lags peaks (D,) (peaks + L <= len(x): lags of the bank's output), batched:
    (lags (D,) [samples, fractional], SNRs (D,) after integration, carrier offsets (D,) [Hz]).

    The offset: the peak of the spectrum of x times the conjugate waveform (4x zero-padded,
    parabolic) within one bank step (0.5 fs / L) of the bank's offsets_hz (D,). The lag: the band-limited peak of the correlation
    with the waveform so modulated, on a segment around each peak. SNR = |y|^2 / level - 1
    (E|y|^2 = |a|^2 E_s^2 + level)."""
    length = len(s)
    d_count = len(peaks)
    n = np.arange(length)
    rows = peaks[:, None] + n  # (D, L)
    u = x[rows] * np.conj(s)
    if np.any(offsets_hz):  # the bank's offset removed
        u = u * np.conj(correlation.tone(offsets_hz / fs, length))
    # the 4x zero-padded spectrum only where the offset can be: within one bank step (0.5 fs / L,
    # twice the farthest an offset the bank covers is from its nearest) of the bank's offset, and a
    # bin beyond for the parabola: a few bins of the DFT, summed directly, not the n_f-point FFT
    n_f = 1 << int(np.ceil(np.log2(4 * length)))
    reach = int(np.ceil(0.5 * n_f / length)) + 1
    kb = np.arange(-reach, reach + 1)
    dft = np.exp(-2j * np.pi * np.outer(n, kb) / n_f).astype(np.complex64)  # (L, bins)
    spec = np.abs(u.astype(np.complex64) @ dft)
    j = 1 + np.argmax(spec[:, 1:-1], axis=1)
    a, b, c = (spec[np.arange(d_count), j + i] for i in (-1, 0, 1))
    den = a - 2 * b + c
    frac = np.where(den < 0, 0.5 * (a - c) / np.where(den < 0, den, -1.0), 0.0)
    off = offsets_hz + (kb[j] + frac) / n_f * fs
    # the correlation on a segment around each peak: the segment starts at the peak and its last h
    # samples are the h before it, so that the circular correlation's lags -h..-1 (at the end) hold
    # the right samples and the peak is near lag 0 (samples before the recording are zeros)
    h = 8
    m = 1 << int(np.ceil(np.log2(length + 2 * h + 1)))
    idx = peaks[:, None] + (np.arange(m) + h) % m - h
    inside = (idx >= 0) & (idx < len(x))
    seg = np.where(inside, x[np.clip(idx, 0, len(x) - 1)], 0).astype(np.complex128)
    tmpl = s * correlation.tone(off / fs, length)  # (D, L)
    tf = scipy.fft.fft(tmpl, m, axis=1, workers=1)
    z = scipy.fft.fft(seg, axis=1, workers=1) * np.conj(tf)
    k0 = np.zeros(d_count, dtype=int)
    w = correlation.omegas(m)
    # only the bins where a template has power: the others add nothing to the sums (a burst of
    # a part of the band, as the tests' PN at half of it, halves the band-limited peak's work)
    power = (np.abs(tf) ** 2).mean(axis=0)
    band = power > 1e-12 * power.max()
    zb, wb = z[:, band], w[band]
    if peak == "sinc":
        tau, peak_sum = correlation.peak_sinc_batch(zb, k0, w=wb, value=True)
    else:
        tau = np.array([correlation.refine_peak(z[i], 0, peak) for i in range(d_count)])
        peak_sum = (zb * np.exp(1j * wb * tau[:, None])).sum(axis=1)
    r = np.abs(peak_sum) / m
    snr = np.maximum(r**2 / level - 1.0, 1e-12)
    return peaks + tau, snr, off


def associate(per_uav: Sequence[Sequence[Measurement]], max_spread: float) -> tuple[list[list[Measurement]], Counter]:
    """Group every UAV's bursts into emissions: sorted by time, a burst within max_spread [s] of a
    group's first joins it (one per UAV: the highest SNR). Groups heard by one UAV only are dropped."""
    allm = sorted((m for ms in per_uav for m in ms), key=lambda m: m.toa_ns)
    spread = round(max_spread * 1e9)
    groups: list[list[Measurement]] = []
    for m in allm:
        if groups and m.toa_ns - groups[-1][0].toa_ns <= spread:
            groups[-1].append(m)
        else:
            groups.append([m])
    dropped: Counter = Counter()
    out = []
    for g in groups:
        best: dict[int, Measurement] = {}
        for m in g:
            if m.uav in best:
                dropped["a second burst at one UAV within max_spread"] += 1
                if m.snr <= best[m.uav].snr:
                    continue
            best[m.uav] = m
        if len(best) < 2:
            dropped["heard by one UAV only"] += 1
            continue
        out.append([best[u] for u in sorted(best)])
    return out, dropped


# --------------------------------------------------------------------------- GCC


def gcc_pair(
    x1: np.ndarray, xj: np.ndarray, max_lag: int, bank_bins: int, settings: Settings
) -> tuple[float, float, float, float]:
    """The delay of xj against x1 (both (N,), the same instants): (lag [samples], variance
    [samples^2], SNR after integration, carrier offset [cycles/sample]). Lags within +-max_lag;
    carrier offsets (differential Doppler) searched over +-bank_bins / (2N) cycles/sample."""
    tau, var, snr, nu = gcc_batch(x1[None, :], xj[None, :], max_lag, bank_bins, settings)
    return float(tau[0]), float(var[0]), float(snr[0]), float(nu[0])


def gcc_batch(
    x1: np.ndarray, xj: np.ndarray, max_lag: int, bank_bins: int, settings: Settings
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """gcc_pair over W windows at once: x1, xj (W, N) -> (lags, variances, SNRs, offsets), each (W,).

    The integer lag and a coarse offset (cross-ambiguity by blocks, _coarse), the offset refined
    (_fine_offsets) and removed exactly; then the samples both hold at the integer lag k0 (the others
    would count as noise: at 30 dB per sample 40 of 8192 samples would double the sigma), less the few
    (at most some 0.5 %, from both ends) that bring their count to a fast FFT length, give the fraction
    of a sample left, on their own spectra, and its sigma from the same spectra (_gcc_sigma)."""
    w_count, n = x1.shape
    half = -(-bank_bins // 2)  # coarse offsets -half..half / N
    k0, s = _coarse(x1, xj, max_lag, half, settings.weighting)
    nu = _fine_offsets(x1, xj, k0, s) if bank_bins else np.zeros(w_count)
    tau, var, snr = np.zeros(w_count), np.zeros(w_count), np.zeros(w_count)
    lengths = np.array([scipy.fft.prev_fast_len(n - abs(int(k)), real=False) for k in k0])
    for length in np.unique(lengths):  # windows of one length transformed together
        rows = np.flatnonzero(lengths == length)
        a1 = np.empty((len(rows), length), dtype=x1.dtype)
        aj = np.empty((len(rows), length), dtype=xj.dtype)
        e = (n - np.abs(k0[rows]) - length) // 2
        first = np.maximum(0, k0[rows]) + e  # where each overlap starts in xj (in x1: max(0, -k0) + e)
        # the offset removed exactly, xj[t] exp(-2 pi i nu t), in complex64 (the FFTs' precision), as
        # the overlap is cut out
        turn = (
            correlation.tone(-nu[rows], length, aj.dtype, np.exp(-2j * np.pi * nu[rows] * first)) if bank_bins else None
        )
        for i, w in enumerate(rows):
            start = int(first[i] - max(0, int(k0[w])) + max(0, -int(k0[w])))
            a1[i] = x1[w, start : start + length]
            src = xj[w, int(first[i]) : int(first[i]) + length]
            if turn is None:
                aj[i] = src
            else:
                np.multiply(src, turn[i], out=aj[i])
        f1a = scipy.fft.fft(a1, axis=1, workers=1)
        fja = scipy.fft.fft(aj, axis=1, workers=1)
        # the fraction of a sample and its sigma by plain cross-correlation about k0 whatever the
        # weighting: PHAT's own first-order sigma was 1.2-1.4x too small from -5 to 20 dB and 5x at 30 dB
        # (its data-dependent weights), and a too-small sigma is a confidently wrong TOA; PHAT picks k0
        cross = fja * np.conj(f1a)
        if settings.peak == "sinc":
            frac, total = correlation.peak_sinc_batch(cross, np.zeros(len(rows)), value=True)
        else:
            frac, total = np.array([correlation.refine_peak(gi, 0, settings.peak) for gi in cross]), None
        v, q = _gcc_sigma(f1a, fja, frac, settings, cross, total)
        tau[rows], var[rows], snr[rows] = k0[rows] + frac, v, q
    return tau, var, snr, nu


def _coarse_blocks(n: int, max_lag: int, half: int) -> tuple[int, int, int]:
    """(FFT size F, block length B, blocks) of the coarse search over N = n samples: F the power of two
    >= 2 (2 max_lag + 1) (cheap and at least half its lags wanted), B = F - 2 max_lag (the lags
    +-max_lag of a block of B within F, no wrap), at most N / (8 half) (the block's phase turns by
    at most 1/8 cycle at the largest offset half / N: at most sinc(1/8), 0.2 dB, lost to it)."""
    f = 1 << int(np.ceil(np.log2(2 * (2 * max_lag + 1))))
    b = f - 2 * max_lag
    if half:
        b = max(1, min(b, n // (8 * half)))
    return f, b, -(-n // b)


def _coarse(x1: np.ndarray, xj: np.ndarray, max_lag: int, half: int, weighting: str) -> tuple[np.ndarray, np.ndarray]:
    """The integer lag k0 (W,) within +-max_lag and the coarse offset s (W,) (xj's carrier s / N cycles
    per sample above x1's, |s| <= half) of the largest |r| of x1, xj (W, N): the cross-ambiguity
    function by blocks. Each block of B samples of x1 is correlated with xj over the lags (an F-point
    FFT of each, zero outside the window: the window's linear correlation), and the blocks' cross
    spectra are summed with each offset's phase at the block's start, the offset's turn within a
    block neglected (_coarse_blocks); one inverse FFT per offset. Offsets 1 / N apart: at most
    sinc(1/2), 3.9 dB, lost between two, enough to find the lag; the offset itself is then estimated
    finely (_fine_offsets)."""
    w_count, n = x1.shape
    f, b, nb = _coarse_blocks(n, max_lag, half)
    # each block of x1 zero-padded to F, conjugated and reversed circularly (y[t] = conj(x[-t mod F])):
    # its FFT is conj(FFT(x)), the conjugate the cross spectrum wants without a pass of its own.
    # np.empty and the zeros written where needed: np.zeros of megabytes maps fresh pages each call
    a = np.empty((w_count, nb, f), dtype=np.complex64)
    a[:, :, 1 : f - b + 1] = 0
    whole = n // b
    src = x1[:, : whole * b].reshape(w_count, whole, b)
    np.conjugate(src[:, :, 0], out=a[:, :whole, 0])
    np.conjugate(src[:, :, :0:-1], out=a[:, :whole, f - b + 1 :])
    if whole < nb:
        rem = n - whole * b
        np.conjugate(x1[:, whole * b], out=a[:, whole, 0])
        a[:, whole, f - b + 1 : f - rem + 1] = 0
        np.conjugate(x1[:, whole * b + rem - 1 : whole * b : -1], out=a[:, whole, f - rem + 1 :])
    x1f = scipy.fft.fft(a, axis=2, workers=1, overwrite_x=True)  # conj(FFT of the blocks)
    pad = np.empty((w_count, max((nb - 1) * b + f, max_lag + n)), dtype=np.complex64)
    pad[:, :max_lag] = 0
    pad[:, max_lag : max_lag + n] = xj  # block k's segment starts max_lag before the block
    pad[:, max_lag + n :] = 0
    segs = np.lib.stride_tricks.sliding_window_view(pad, f, axis=1)[:, : (nb - 1) * b + 1 : b]
    cross = scipy.fft.fft(segs, axis=2, workers=1)
    cross *= x1f
    shifts = np.arange(-half, half + 1)
    phase = np.exp(-2j * np.pi * np.outer(shifts, np.arange(nb) * b) / n).astype(np.complex64)  # (S, nb)
    spec = phase @ cross  # (W, S, F): each offset's cross spectrum
    if weighting == "phat":
        spec = spec / np.maximum(np.abs(spec), 1e-30)
    r = np.abs(scipy.fft.ifft(spec, axis=2, workers=1, overwrite_x=True)[:, :, : 2 * max_lag + 1])
    best = np.argmax(r.reshape(w_count, -1), axis=1)
    return best % (2 * max_lag + 1) - max_lag, shifts[best // (2 * max_lag + 1)]


def _fine_offsets(x1: np.ndarray, xj: np.ndarray, k0: np.ndarray, s: np.ndarray) -> np.ndarray:
    """The carrier offsets (W,) [cycles/sample] of xj against x1 (W, N) at lags k0 (W,): the peak of the
    spectrum of xj[n + k0] conj(x1[n]) (circularly; 4x zero-padded, parabolic) within a coarse step
    (1 / N) of the coarse offsets s / N. A bin-level residual would turn the cross spectrum's phase
    over the window and cost accuracy. Only the 4x-padded spectrum's bins the search looks at are
    summed (a DFT of 11 bins about 4 s, not the 4N-point FFT)."""
    w_count, n = x1.shape
    u = np.conj(x1)
    for i in range(w_count):
        k = int(k0[i]) % n
        u[i, : n - k] *= xj[i, k:]  # xj[(t + k0) mod N] conj(x1[t])
        u[i, n - k :] *= xj[i, :k]
    bins = np.arange(4 * int(s.min()) - 5, 4 * int(s.max()) + 6)
    spec = np.abs(u @ _dft_columns(n, int(bins[0]), len(bins), u.dtype))  # (W, bins)
    first = 4 * s - 5 - bins[0]  # each window's 11 bins: 4 s - 5 .. 4 s + 5
    cols = first[:, None] + np.arange(11)
    near = np.take_along_axis(spec, cols, axis=1)
    j = 1 + np.argmax(near[:, 1:-1], axis=1)  # within +-4 bins (1 / N) of 4 s
    a, b_, c = (near[np.arange(w_count), j + i] for i in (-1, 0, 1))
    den = a - 2 * b_ + c
    frac = np.where(den < 0, 0.5 * (a - c) / np.where(den < 0, den, -1.0), 0.0)
    return (bins[cols[np.arange(w_count), j]] + frac) / (4 * n)


@functools.lru_cache(maxsize=8)
def _dft_columns(n: int, first: int, count: int, dtype: npt.DTypeLike) -> np.ndarray:
    """exp(-2 pi i k t / (4 n)) for t < n and the bins k = first .. first + count - 1 of the 4n-point
    grid, (n, count) of dtype (cached: the same few bins for every window of a recording)."""
    cols = np.ascontiguousarray(correlation.tone(-np.arange(first, first + count) / (4 * n), n, dtype).T)
    cols.flags.writeable = False
    return cols


def _gcc_sigma(
    f1: np.ndarray,
    fj: np.ndarray,
    frac: np.ndarray,
    settings: Settings,
    cross: np.ndarray | None = None,
    total: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(variances (D,) [samples^2], SNRs (D,) after integration) of the delays of xj against x1 from the
    spectra f1, fj (D, N') of the samples both hold at the integer lag, fj's still `frac` (D,) samples behind
    (correlation.gcc_variance): per bin, smoothed over `smooth_bins` bins, the auto spectra S11, Sjj
    and the aligned cross spectrum's real part R (the signal's power times the two gains, unbiased:
    not clipped, as the noise would bias a clipped one up where there is no signal). The noise term
    of the variance, gain^2 P n1 + P nj + n1 nj, is S11 Sjj - R^2 (whatever the two gains), times
    K / (K - 1) for the K bins averaged. cross: fj conj(f1) if the caller has it; total: the sum of
    cross's bins aligned (sum_k cross_k exp(i w_k frac), the peak's, D), if the caller has it."""
    g = fj * np.conj(f1) if cross is None else cross.copy()
    if total is None:
        correlation.apply_ramp(g, frac)
        total = g.sum(axis=1, dtype=np.complex128)
        g *= (np.conj(total) / np.maximum(np.abs(total), 1e-300)).astype(g.dtype)[:, None]
    else:  # aligned and turned real in one pass
        correlation.apply_ramp(g, frac, np.conj(total) / np.maximum(np.abs(total), 1e-300))
    k = max(3, settings.smooth_bins | 1)
    r = correlation.smooth(g.real, k)
    s11 = correlation.smooth(f1.real**2 + f1.imag**2, k)  # |fj e^{i w frac}|^2 = |fj|^2
    sjj = correlation.smooth(fj.real**2 + fj.imag**2, k)
    noise = s11  # S11 Sjj - R^2, in s11's place (a few MB less to map a batch)
    noise *= sjj
    noise -= np.square(r, out=sjj)
    np.maximum(noise, 0.0, out=noise)
    noise *= k / (k - 1)
    var = correlation.gcc_variances(r, noise, 1.0)  # plain cross-correlation's (gcc_batch)
    positive = r.sum(axis=1) > 0
    b_rms = np.zeros(len(r))
    if positive.all():
        b_rms = correlation.rms_bandwidths(r, 1.0)
    elif positive.any():
        b_rms[positive] = correlation.rms_bandwidths(r[positive], 1.0)
    ok = (b_rms > 0) & np.isfinite(var) & (var > 0)
    snr = np.zeros(len(r))
    snr[ok] = 1 / (8 * np.pi**2 * b_rms[ok] ** 2 * var[ok])
    return var, snr


GCC_BATCH = 16  # windows measured at once (some 10 MB of spectra at 20 000 samples a window)


def gcc_toas(recs: Sequence[Recording], settings: Settings) -> ToaResult:
    """TOAs relative to UAV 1's over windows of UAV 1's recording (the module doc)."""
    first = recs[0]
    fs = first.sample_rate
    n = round(settings.window * fs)
    if n < 16:
        raise RecordingError(f"{first.path}: the window ({settings.window:g} s) holds {n} samples (16 at least)")
    max_lag = max(1, int(np.ceil(settings.max_spread * fs)))
    bank_bins = int(np.ceil(settings.offset_for(first.frequency) * 2 * n / fs - 1e-9))
    res = ToaResult([], "gcc")
    res.detections = [0] * len(recs)
    group = 0
    windows = 0
    for seg in first.segments:
        starts = list(range(seg.start, seg.start + seg.count - n + 1, n))
        for c0 in range(0, len(starts), GCC_BATCH):
            chunk = starts[c0 : c0 + GCC_BATCH]
            x1 = first.samples[chunk[0] : chunk[-1] + n].reshape(len(chunk), n)  # windows back to back
            found: dict[tuple[int, int], Measurement | None] = {}
            for j, r in enumerate(recs[1:], start=2):
                got = [_samples_at(r, first.time_ns(a), n) for a in chunk]
                have = [i for i, g in enumerate(got) if g is not None]
                if have:
                    xj = np.stack([got[i][0] for i in have])  # type: ignore[index]
                    x1h = x1 if len(have) == len(chunk) else x1[have]
                    tau, var, snr, nu = gcc_batch(x1h, xj, max_lag, bank_bins, settings)
                for h, i in enumerate(have):
                    t_a, t_j = first.time_ns(chunk[i]), got[i][1]  # type: ignore[index]
                    centre = t_a + round(n / 2 / fs * 1e9)
                    toa = centre + (t_j - t_a) + round(tau[h] / fs * 1e9)
                    found[(i, j)] = Measurement(j, toa, float(np.sqrt(var[h])) / fs, float(snr[h]), nu[h] * fs)
            for i, a in enumerate(chunk):
                windows += 1
                t_a = first.time_ns(a)
                centre = t_a + round(n / 2 / fs * 1e9)
                rows = [Measurement(1, centre, 0.0, float("inf"), 0.0, group)]
                for j in range(2, len(recs) + 1):
                    m = found.get((i, j))
                    if m is None:
                        res.dropped[f"UAV {j} not recording in the window"] += 1
                        continue
                    if 10 * np.log10(max(m.snr, 1e-30)) < settings.min_snr_db:
                        res.dropped["ambiguous (below min_snr_db)"] += 1
                        continue
                    res.detections[j - 1] += 1
                    m.group = group
                    rows.append(m)
                if len(rows) >= 2:
                    res.detections[0] += 1
                    res.rows.extend((centre, m) for m in rows)
                    group += 1
    res.details["windows"] = windows
    res.details["offset_bins"] = 2 * -(-bank_bins // 2) + 1  # coarse offsets searched per window
    return res


def _samples_at(r: Recording, t_ns: int, n: int) -> tuple[np.ndarray, int] | None:
    """n samples of r from the sample nearest GPS time t_ns within one capture, and that sample's
    GPS time [ns]; None if r does not record there."""
    for seg in r.segments:
        i = round((t_ns - seg.gps_ns) * 1e-9 * r.sample_rate)
        if 0 <= i and i + n <= seg.count:
            return r.samples[seg.start + i : seg.start + i + n], seg.gps_ns + round(i / r.sample_rate * 1e9)
    return None


# --------------------------------------------------------------------------- the command's work


def toa(paths: Sequence[str | Path], waveform: str | Path | None, settings: Settings) -> ToaResult:
    """Read the recordings (and the waveform) and measure; raises RecordingError."""
    if len(paths) < 2:
        raise RecordingError("foxhunt toa: give at least two recordings (one per UAV, UAV 1 first)")
    if settings.weighting not in GCC_WEIGHTS:
        raise ValueError(f"unknown weighting {settings.weighting!r}")
    recs = [read_recording(p) for p in paths]
    check_recordings(recs)
    described = [
        {
            "uav": i,
            "path": str(r.path),
            "datatype": r.datatype,
            "sample_rate": r.sample_rate,
            "frequency": r.frequency,
            "samples": len(r.samples),
            "captures": [
                {"sample_start": s.start, "gps_time": gpstime.text(gpstime.from_ns(s.gps_ns))} for s in r.segments
            ],
        }
        for i, r in enumerate(recs, start=1)
    ]
    if waveform is None:
        res = gcc_toas(recs, settings)
        res.details["recordings"] = described
        return res
    w = read_waveform(waveform, recs[0].sample_rate)
    per_uav = []
    dropped: Counter = Counter()
    for i, r in enumerate(recs, start=1):
        ms, d = matched_filter_toas(r, w, settings, i)
        per_uav.append(ms)
        dropped.update(d)
    groups, d = associate(per_uav, settings.max_spread)
    dropped.update(d)
    res = ToaResult([], "matched_filter", dropped, [len(ms) for ms in per_uav])
    for gi, g in enumerate(groups):
        tag = min(m.toa_ns for m in g)
        for m in g:
            m.group = gi
            res.rows.append((tag, m))
    res.details["recordings"] = described
    res.details["waveform_samples"] = len(w)
    res.details["waveform_rms_bandwidth_hz"] = correlation.rms_bandwidth(
        np.abs(np.fft.fft(w, 4 * len(w))) ** 2, recs[0].sample_rate
    )
    res.details["offset_bins"] = len(
        detection.offsets(settings.offset_for(recs[0].frequency), len(w), recs[0].sample_rate)
    )
    return res


def csv_rows(res: ToaResult) -> list[list[Any]]:
    """toa.csv's rows: gps_time and toa as exact decimal text to the ns."""
    return [
        [
            gpstime.text(gpstime.from_ns(tag)),
            m.uav,
            gpstime.text(gpstime.from_ns(m.toa_ns)),
            m.sigma,
            round(10 * np.log10(m.snr), 3) if np.isfinite(m.snr) else "",
        ]
        for tag, m in res.rows
    ]


@dataclass
class ToaReport:
    """What `foxhunt toa` made: the result and toa.json's content (without its version)."""

    result: ToaResult
    summary: dict


def report(paths: Sequence[str | Path], waveform: str | Path | None, settings: Settings) -> ToaReport:
    """Measure (`toa`) and describe it for toa.json: counts, what was dropped and why, the method,
    the settings."""
    res = toa(paths, waveform, settings)
    recs = res.details.pop("recordings")
    emissions = len({tag for tag, _ in res.rows})
    method = (
        {
            "name": "matched_filter",
            "waveform": str(waveform),
            "toa": "the arrival time of the waveform's first sample (absolute GPS time)",
            "sigma_toa": "Cramér-Rao sigma 1 / (2 pi B_rms sqrt(2 SNR)) of the waveform's RMS bandwidth at "
            "the burst's own SNR after integration",
            "gps_time": "the emission's tag: the earliest of its TOAs",
        }
        if waveform is not None
        else {
            "name": "gcc",
            "weighting": settings.weighting,
            "toa": "UAV 1's is the window's centre, UAV j's that plus its delay against UAV 1 (relative to UAV 1's)",
            "sigma_toa": "UAV j's: the delay's first-order sigma from the window's own spectra "
            "(docs/signals.md); UAV 1's 0 (the reference: the pair's error is in UAV j's row)",
            "gps_time": "the window's centre on UAV 1's recording",
        }
    )
    summary = {
        "recordings": recs,
        "method": method,
        "settings": {**settings.__dict__, "max_offset": settings.offset_for(recs[0]["frequency"])},
        "rows": len(res.rows),
        "emissions": emissions,
        "detections_per_uav": res.detections,
        "dropped": dict(sorted(res.dropped.items())),
        "dropped_total": int(sum(res.dropped.values())),
        **res.details,
    }
    return ToaReport(res, summary)
