"""Detection of a known burst: a matched filter bank over carrier offsets and a CFAR threshold.

The matched filter output y(l) = sum_n x[l + n] conj(s[n]) e^{-i 2 pi f n / fs} is computed by
overlap-save FFT blocks for each offset f of a bank spaced half the burst's coherence width apart
(0.5 fs / L: at most 0.9 dB lost between two offsets, |sinc(0.25)|). In noise alone (complex
Gaussian) |y|^2 is exponential, so its level (mean) is median(|y|^2) / ln 2, robust to the bursts
occupying a small share of the lags, and the threshold eta * level with
eta = ln(K cells / pfa) lets pfa false alarms through over a whole recording of `cells` lags and K
offsets (constant false-alarm rate: the level is the recording's own).
"""

from __future__ import annotations

import numpy as np
import scipy.fft

LN2 = float(np.log(2.0))


def offsets(max_offset: float, length: int, sample_rate: float) -> np.ndarray:
    """The bank's carrier offsets (K,) [Hz]: 0, +-d, +-2d, ..., d = 0.5 fs / length, as many as put every
    offset within +-max_offset within d / 2 of one of them."""
    d = 0.5 * sample_rate / length
    k = max(0, int(np.ceil(max_offset / d - 0.5 - 1e-9)))
    return np.arange(-k, k + 1) * d


def block_size(length: int) -> int:
    """The overlap-save FFT size for a template of `length` samples: a power of two >= 4 length and
    >= 65536 (per sample the cheapest of pocketfft's sizes on one core, benchmarks/bench_toa.py)."""
    return max(1 << 16, 1 << int(np.ceil(np.log2(4 * length))))


def matched_filter_bank(
    x: np.ndarray, template: np.ndarray, offsets_hz: np.ndarray, sample_rate: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """|y|^2 over the lags l = 0 .. S - L of x (S,) against template (L,): the bank's largest
    (S - L + 1,) float32, the offset index giving it (S - L + 1,) int, and offset 0's |y|^2 (for
    the level). Offsets are rounded to the FFT grid (fs / nfft, finer than a bank step)."""
    s_len, l_len = len(x), len(template)
    n_out = s_len - l_len + 1
    nfft = block_size(l_len)
    step = nfft - l_len + 1
    shifts = np.round(np.asarray(offsets_hz) / sample_rate * nfft).astype(int)
    spec = np.conj(scipy.fft.fft(template.astype(np.complex64), nfft))
    specs = [np.roll(spec, sh) for sh in shifts]  # the template modulated by +f: its spectrum moved up
    best = np.empty(n_out, dtype=np.float32)
    which = np.zeros(n_out, dtype=np.int16)
    zero = np.empty(n_out, dtype=np.float32) if len(shifts) > 1 else best
    i0 = int(np.flatnonzero(shifts == 0)[0]) if np.any(shifts == 0) else 0
    xs = x.astype(np.complex64, copy=False)
    prod = np.empty(nfft, dtype=np.complex64)
    scratch = np.empty(step, dtype=np.float32)
    for a in range(0, n_out, step):
        m = min(step, n_out - a)
        xf = scipy.fft.fft(xs[a : a + nfft], nfft, workers=1)
        for j, sp in enumerate(specs):
            y = scipy.fft.ifft(np.multiply(xf, sp, out=prod), workers=1, overwrite_x=True)[:m]
            # |y|^2 without abs's square root, straight into the output where it can go
            p = best[a : a + m] if j == 0 else scratch[:m]
            np.multiply(y.real, y.real, out=p)
            p += y.imag * y.imag
            if j > 0:
                better = p > best[a : a + m]
                best[a : a + m][better] = p[better]
                which[a : a + m][better] = j
            if j == i0 and zero is not best:
                zero[a : a + m] = p
    return best, which, zero


def noise_level(power: np.ndarray) -> float:
    """The mean of |y|^2 in noise alone: median / ln 2 (bursts occupy few lags)."""
    sample = power[:: max(1, len(power) // 200_000)]
    return float(np.median(sample)) / LN2


def threshold_factor(cells: int, bank: int, pfa: float) -> float:
    """eta with P(any of cells x bank exponentials > eta x level) ~ pfa."""
    return float(np.log(max(cells, 1) * max(bank, 1) / pfa))


def peaks(power: np.ndarray, threshold: float, guard: int) -> np.ndarray:
    """Lags (D,) ascending of the local maxima above threshold, each the largest within +-guard lags
    (one burst, its sidelobes and its echoes within the burst's length give one detection)."""
    above = np.flatnonzero(power > threshold)
    if len(above) == 0:
        return above
    order = above[np.argsort(power[above])[::-1]]
    taken = np.zeros(len(power), dtype=bool)
    kept = []
    for i in order:
        if taken[i]:
            continue
        kept.append(i)
        taken[max(0, i - guard) : i + guard + 1] = True
    return np.sort(np.asarray(kept, dtype=np.int64))
