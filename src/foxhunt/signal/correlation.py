"""Delay estimation by correlation: sub-sample peaks, RMS bandwidth and the delay's sigma.

Conventions: a correlation is given by its spectrum Z (M,) complex in FFT order, r(l) = ifft(Z)(l);
its value between samples is the band-limited one, r(tau) = (1/M) sum_k Z_k exp(i w_k tau) with w_k the
centred angular frequencies (rad/sample, numpy.fft.fftfreq * 2 pi). Peaks are of |r| (the carrier
phase between two receivers, or of the emitter, is unknown). Delays are in samples unless stated.

The delay's variance of a correlation peak (first order in the noise, derived in docs/signals.md):
with per-bin signal power P_k, noise powers n1_k, n2_k (n2 = 0 for a known waveform) and the
weighting W_k (1: plain; 1/|G_k|: PHAT),

    var = sum_k (w_k - wbar)^2 W_k^2 (P_k (n1_k + n2_k) + n1_k n2_k) / 2 / (sum_k (w_k - wbar)^2 W_k P_k)^2,

where P (n1 + n2) + n1 n2 = S11 S22 - |S12|^2 of the auto and cross spectra (whatever the gains).

wbar = sum w W P / sum W P. For a known waveform it is the Cramér-Rao bound
var >= 1 / (8 pi^2 B_rms^2 SNR) [s^2], SNR = E/N0 after integration, B_rms the RMS bandwidth [Hz].
"""

from __future__ import annotations

import functools

import numpy as np
import numpy.typing as npt
import scipy.ndimage

PEAK_METHODS = ("sinc", "parabolic", "upsample")
UPSAMPLE = 16  # the upsampled-FFT method's factor


def omegas(m: int) -> np.ndarray:
    """Centred angular frequencies (m,) [rad/sample] in FFT order."""
    return 2 * np.pi * np.fft.fftfreq(m)


def tone(freq: np.ndarray, n: int, dtype: npt.DTypeLike = np.complex128, scale: np.ndarray | None = None) -> np.ndarray:
    """exp(2 pi i f_d k) for k < n, (D, n) of dtype (complex128 or complex64), of frequencies freq (D,)
    [cycles/sample], times scale (D,) complex if given: as the products of two tables of about
    sqrt(n) exponentials each (k = a b + c; scale folded into one), a complex multiply an element
    instead of an exponential, to the dtype's precision."""
    f = np.atleast_1d(np.asarray(freq, dtype=float))
    b = max(1, int(np.ceil(np.sqrt(n))))
    a = -(-n // b)
    hi: np.ndarray = np.exp(2j * np.pi * np.outer(f, np.arange(a) * b))
    if scale is not None:
        hi *= np.asarray(scale)[:, None]
    hi = hi.astype(dtype)
    lo: np.ndarray = np.exp(2j * np.pi * np.outer(f, np.arange(b))).astype(dtype)
    return (hi[:, :, None] * lo[:, None, :]).reshape(len(f), a * b)[:, :n]


def apply_ramp(x: np.ndarray, tau: np.ndarray, scale: np.ndarray | None = None) -> None:
    """x (D, m) *= exp(i omegas(m) tau_d) scale_d in place (x in FFT order, tau (D,) [samples], scale
    (D,) complex or None): the spectra delayed by -tau, through tone's tables for the non-negative
    and the negative frequencies."""
    m = x.shape[1]
    tau = np.atleast_1d(np.asarray(tau, dtype=float))
    c = np.ones(len(tau), dtype=complex) if scale is None else np.asarray(scale, dtype=complex)
    npos = (m - 1) // 2 + 1  # fftfreq's non-negative frequencies
    x[:, :npos] *= tone(tau / m, npos, x.dtype, c)
    x[:, npos:] *= tone(tau / m, m - npos, x.dtype, c * np.exp(2j * np.pi * tau * (npos - m) / m))


def ramp(m: int, tau: np.ndarray, dtype: npt.DTypeLike = np.complex128) -> np.ndarray:
    """exp(i omegas(m) tau_d), (D, m) of dtype in FFT order: the spectrum's phase ramp of a delay of
    -tau (D,) [samples] (apply_ramp on ones)."""
    tau = np.atleast_1d(np.asarray(tau, dtype=float))
    e = np.ones((len(tau), m), dtype=dtype)
    apply_ramp(e, tau)
    return e


def rms_bandwidth(power: np.ndarray, sample_rate: float) -> float:
    """RMS bandwidth [Hz] about the mean frequency of a power spectrum power (M,) in FFT order."""
    return float(rms_bandwidths(np.asarray(power)[None, :], sample_rate)[0])


def rms_bandwidths(power: np.ndarray, sample_rate: float) -> np.ndarray:
    """rms_bandwidth of each row of power (D, M) -> (D,) [Hz] (from the moments sum p w^j, j <= 2)."""
    m = np.maximum(np.asarray(power, dtype=float), 0.0) @ _basis(power.shape[-1]).T
    with np.errstate(divide="ignore", invalid="ignore"):
        mean = m[:, 1] / m[:, 0]
        return np.sqrt(np.maximum(m[:, 2] / m[:, 0] - mean**2, 0.0)) * sample_rate / (2 * np.pi)


def crb_sigma(b_rms, snr) -> np.ndarray:
    """The delay's Cramér-Rao sigma [s] of RMS bandwidth b_rms [Hz] at SNR (E/N0, linear), (M,)."""
    return 1.0 / (2 * np.pi * np.asarray(b_rms) * np.sqrt(2 * np.asarray(snr, dtype=float)))


# terms of the band-limited sums' series in the lag d: the remainder (pi |d|)^P / P! is 1e-12 of the
# sums at |d| = 1 (the farthest a peak is looked for) and below 1e-16 within |d| <= 0.6
TAYLOR_TERMS = 24


def _vander(w: np.ndarray) -> np.ndarray:
    """w^p for p < TAYLOR_TERMS, (TAYLOR_TERMS, K) (this layout, used as x @ v.T: OpenBLAS is several
    times slower with the (K, TAYLOR_TERMS) one)."""
    return np.ascontiguousarray(np.vander(w, TAYLOR_TERMS, increasing=True).T)


@functools.lru_cache(maxsize=4)
def _powers(m: int) -> np.ndarray:
    """omegas(m)^p for p < TAYLOR_TERMS, (TAYLOR_TERMS, m) [(rad/sample)^p] (cached: one per window size)."""
    v = _vander(omegas(m))
    v.flags.writeable = False
    return v


def peak_sinc(z: np.ndarray, k0: int, iterations: int = 6) -> float:
    """The peak of |r| near integer lag k0 by Newton's method on the band-limited |r(tau)|^2: the
    exact (sinc) interpolation of the correlation, unbiased for any spectrum. Steps are held
    within +-1 sample, the result within +-1 of k0."""
    return float(peak_sinc_batch(np.asarray(z)[None, :], np.array([k0]), iterations)[0])


def peak_sinc_batch(
    z: np.ndarray, k0: np.ndarray, iterations: int = 6, w: np.ndarray | None = None, value: bool = False
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """peak_sinc over a batch: z (D, K) spectra, k0 (D,) integer lags -> (D,) lags [samples]. w (K,)
    [rad/sample] the bins' frequencies when z holds only some bins of an M-point spectrum (those
    where the others are zero: the same sums); None: all M, omegas(M). value: also the sums
    sum_k z_k exp(i w_k tau) (D,) complex at the lags found (M r(tau)).

    The sums at tau = k0 + d are a power series in d: sum_k z_k e^{i w_k k0} e^{i w_k d} =
    sum_p (i d)^p / p! mu_p with the moments mu_p = sum_k z_k e^{i w_k k0} w_k^p, so the moments are
    summed once (a matrix product over the K bins) and every Newton step is a polynomial in d
    (|d| <= 1: TAYLOR_TERMS terms, to 1e-12 of the sums at |d| = 1 and double precision within
    |d| <= 0.6), instead of K complex exponentials a step."""
    z = np.asarray(z)
    powers = _powers(z.shape[1]) if w is None else _vander(w)
    w = omegas(z.shape[1]) if w is None else w
    k0 = np.asarray(k0, dtype=float)
    zk = z * np.exp(1j * np.outer(k0, w)) if np.any(k0) else z
    # (D, P) by one real product of the real and imaginary parts stacked, not a complex one
    parts = np.empty((len(zk), 2, zk.shape[1]))
    parts[:, 0], parts[:, 1] = zk.real, zk.imag
    m2 = parts.reshape(2 * len(zk), -1) @ powers.T
    mu = m2[0::2] + 1j * m2[1::2]
    p = np.arange(TAYLOR_TERMS)
    c = mu * (1j**p)  # r^(j)(d) = sum_p c_{p+j} d^p / p!
    inv_fact = 1.0 / np.cumprod(np.r_[1.0, p[1:]])

    def sums(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q = d[:, None] ** p * inv_fact  # (D, P): d^p / p!
        return (c * q).sum(axis=1), (c[:, 1:] * q[:, :-1]).sum(axis=1), (c[:, 2:] * q[:, :-2]).sum(axis=1)

    d = np.zeros_like(k0)
    for _ in range(iterations):
        r, r1, r2 = sums(d)
        g = 2 * (r.conj() * r1).real
        h = 2 * (np.abs(r1) ** 2 + (r.conj() * r2).real)
        step = np.where(h < 0, np.clip(-g / np.where(h < 0, h, -1.0), -0.5, 0.5), 0.25 * np.sign(g))
        d = np.clip(d + step, -1.0, 1.0)
        if np.all(np.abs(step) < 1e-7):
            break
    if value:
        return k0 + d, sums(d)[0]
    return k0 + d


def peak_parabolic(mag: np.ndarray, k0: int) -> float:
    """The vertex of the parabola through |r| at k0 - 1, k0, k0 + 1 (circular indices)."""
    m = len(mag)
    a, b, c = mag[(k0 - 1) % m], mag[k0 % m], mag[(k0 + 1) % m]
    den = a - 2 * b + c
    return float(k0 + (0.5 * (a - c) / den if den < 0 else 0.0))


def peak_upsampled(z: np.ndarray, k0: int, factor: int = UPSAMPLE) -> float:
    """|r| evaluated on a grid of 1/factor sample around k0 (a zoomed DFT: the upsampled FFT), its
    largest point refined by a parabola."""
    w = omegas(len(z))
    grid = k0 + np.arange(-factor, factor + 1) / factor
    vals = np.abs(np.exp(1j * np.outer(grid, w)) @ z)
    j = int(np.clip(np.argmax(vals), 1, len(grid) - 2))
    a, b, c = vals[j - 1], vals[j], vals[j + 1]
    den = a - 2 * b + c
    return float(grid[j] + (0.5 * (a - c) / den / factor if den < 0 else 0.0))


def refine_peak(z: np.ndarray, k0: int, method: str = "sinc") -> float:
    """The sub-sample peak of |ifft(z)| near integer lag k0 (a lag in (-M/2, M/2]), by method."""
    if method == "sinc":
        return peak_sinc(z, k0)
    if method == "parabolic":
        return peak_parabolic(np.abs(np.fft.ifft(z)), k0)
    if method == "upsample":
        return peak_upsampled(z, k0)
    raise ValueError(f"unknown peak method {method!r} ({', '.join(PEAK_METHODS)})")


def smooth(x: np.ndarray, width: int) -> np.ndarray:
    """A circular moving average of width bins (odd) along the last axis of x (..., M), in FFT order
    (float64)."""
    width = max(1, int(width) | 1)
    if width == 1:
        return x
    out = np.empty(x.shape)  # given: ndimage's own would be np.zeros, fresh pages each call
    return scipy.ndimage.uniform_filter1d(x, width, axis=-1, mode="wrap", output=out)


def gcc_variance(p: np.ndarray, noise: np.ndarray, weight: np.ndarray) -> float:
    """The delay's variance [samples^2] of a correlation peak (the module's formula): per-bin
    signal power p (M,) (the cross spectrum's, gains included), the noise term noise (M,)
    = P (n1 + n2) + n1 n2 (with gains: g2^2 P n1 + g1^2 P n2 + n1 n2), weighting weight (M,), all in FFT order."""
    return float(gcc_variances(np.asarray(p)[None, :], np.asarray(noise)[None, :], np.asarray(weight)[None, :])[0])


def gcc_variances(p: np.ndarray, noise: np.ndarray, weight: np.ndarray | float) -> np.ndarray:
    """gcc_variance of each row of p, noise (D, M), weight (D, M) or a scalar -> (D,). The sums over
    (w - wbar)^2 expanded into the moments sum x w^j, j <= 2, of the two weighted spectra (one matrix
    product each instead of a pass over the bins per term)."""
    basis = _basis(p.shape[-1])
    if np.ndim(weight) == 0:
        mp, mn = (p @ basis.T) * weight, (noise @ basis.T) * weight**2
    else:
        mp, mn = (weight * p) @ basis.T, (weight**2 * noise) @ basis.T
    with np.errstate(divide="ignore", invalid="ignore"):
        wbar = mp[:, 1] / mp[:, 0]
        num = (mn[:, 2] - 2 * wbar * mn[:, 1] + wbar**2 * mn[:, 0]) / 2
        den = (mp[:, 2] - 2 * wbar * mp[:, 1] + wbar**2 * mp[:, 0]) ** 2
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.inf)


@functools.lru_cache(maxsize=4)
def _basis(m: int) -> np.ndarray:
    """(1, w, w^2) of omegas(m), (3, m) (cached: one per window size; used as x @ b.T, the fast layout
    for OpenBLAS, _vander)."""
    w = omegas(m)
    b = np.stack([np.ones_like(w), w, w**2])
    b.flags.writeable = False
    return b


def shift_spectrum(x: np.ndarray, tau: float) -> np.ndarray:
    """The spectrum (M,) of x delayed by tau samples (circular, band-limited): an FFT phase ramp."""
    return np.fft.fft(x) * np.exp(-1j * omegas(len(x)) * tau)


def delayed(x: np.ndarray, tau: float) -> np.ndarray:
    """x (M,) delayed by a fractional tau samples (circularly) by the FFT phase ramp."""
    return np.fft.ifft(shift_spectrum(x, tau))
