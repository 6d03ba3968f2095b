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
    >= 65536 (a fine grid for the offsets, fs / nfft; per output sample within 20 % of the cheapest
    of pocketfft's sizes on one core, BATCH_BYTES of blocks transformed at once)."""
    return max(1 << 16, 1 << int(np.ceil(np.log2(4 * length))))


BATCH_BYTES = 1 << 22  # blocks transformed by one FFT call: pocketfft runs several transforms in its SIMD lanes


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
    n_blocks = -(-n_out // step)
    best = np.empty(n_blocks * step, dtype=np.float32)  # the last block's tail is cut off at the end
    which = np.zeros(n_blocks * step, dtype=np.int16)
    zero = np.empty(n_blocks * step, dtype=np.float32) if len(shifts) > 1 else best
    i0 = int(np.flatnonzero(shifts == 0)[0]) if np.any(shifts == 0) else 0
    xs = x.astype(np.complex64, copy=False)
    full = max(0, (s_len - nfft) // step + 1) if s_len >= nfft else 0  # blocks lying wholly in x
    windows = np.lib.stride_tricks.sliding_window_view(xs, nfft)[::step] if full else xs[:0, None]
    rows = max(1, BATCH_BYTES // (8 * nfft))
    for b0 in range(0, n_blocks, rows):
        nb = min(rows, n_blocks - b0)
        if b0 + nb <= full:
            blocks = windows[b0 : b0 + nb]
        else:  # blocks running past the end: zero-padded
            blocks = np.zeros((nb, nfft), dtype=np.complex64)
            for i in range(nb):
                a = (b0 + i) * step
                part = xs[a : a + nfft]
                blocks[i, : len(part)] = part
        xf = scipy.fft.fft(blocks, axis=1, workers=1)
        out = slice(b0 * step, (b0 + nb) * step)
        for j, sp in enumerate(specs):
            y = scipy.fft.ifft(xf * sp, axis=1, workers=1, overwrite_x=True)[:, :step]
            # |y|^2 without abs's square root, straight into the output where it can go
            p = best[out] if j == 0 else np.empty(nb * step, dtype=np.float32)
            p2 = p.reshape(nb, step)
            np.multiply(y.real, y.real, out=p2)
            p2 += y.imag * y.imag
            if j > 0:
                better = p > best[out]
                best[out][better] = p[better]
                which[out][better] = j
            if j == i0 and zero is not best:
                zero[out] = p
    return best[:n_out], which[:n_out], zero[:n_out]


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
