"""Synthetic recordings with known truth (for the tests, the study and the benchmark).

Delays are fractional, applied by an FFT phase ramp (exact for band-limited signals); noise is
complex white Gaussian; SNR values are per sample (in-band signal power over total noise power).
"""

from __future__ import annotations

import numpy as np

from foxhunt.signal import correlation


def pn_burst(length: int, rng: np.random.Generator, oversample: int = 2) -> np.ndarray:
    """A unit-power BPSK burst (length,) of random chips held `oversample` samples, low-pass
    filtered (band-limited to fs / oversample) so that fractional delays are exact."""
    chips = rng.choice([-1.0, 1.0], size=-(-length // oversample))
    x = np.repeat(chips, oversample)[:length].astype(complex)
    spec = np.fft.fft(x)
    f = np.fft.fftfreq(length)
    spec[np.abs(f) > 0.5 / oversample] = 0.0
    x = np.fft.ifft(spec)
    return x / np.sqrt(np.mean(np.abs(x) ** 2))


def band_limited_noise(n: int, rng: np.random.Generator, fraction: float = 0.8) -> np.ndarray:
    """Unit-power complex Gaussian noise (n,) occupying |f| < fraction fs / 2."""
    spec = rng.standard_normal(n) + 1j * rng.standard_normal(n)
    spec[np.abs(np.fft.fftfreq(n)) > fraction / 2] = 0.0
    x = np.fft.ifft(spec)
    return x / np.sqrt(np.mean(np.abs(x) ** 2))


def noise(n: int, rng: np.random.Generator, power: float = 1.0) -> np.ndarray:
    """Complex white Gaussian noise (n,) of the given power."""
    return (rng.standard_normal(n) + 1j * rng.standard_normal(n)) * np.sqrt(power / 2)


def place(total: int, signal: np.ndarray, delay: float, offset: float = 0.0, gain: complex = 1.0) -> np.ndarray:
    """A (total,) record holding `signal` starting at the fractional sample `delay` (phase ramp over a
    zero-padded length, so nothing wraps if it fits), times gain and a carrier offset [cycles/sample]."""
    pad = np.zeros(total, dtype=complex)
    k = int(np.floor(delay))
    pad[: len(signal)] = signal
    x = correlation.delayed(pad, delay - k)
    x = np.roll(x, k)
    return gain * x * np.exp(2j * np.pi * offset * np.arange(total))
