"""The random streams of a run: every draw of Monte Carlo run m comes from its own stream,
so run m has the same numbers alone, in any batch, on any worker, and for every planner
(common random numbers).

Run m's stream for a purpose is numpy.random.default_rng(SeedSequence(seed, spawn_key=(m, *KEY)))
with KEY one of the spawn-key suffixes below, each named once here:

  TOA_NOISE = ()    the TOA noise, sigma_toa * standard_normal((K, N)); (m,) is the m-th child
                    of SeedSequence(seed).spawn
  PARTICLES = (1,)  the particle filter's draws (initial cloud, resampling, kernel moves)
  OUTLIERS  = (2,)  which TOAs arrive late: random((K, N)) < outlier_fraction
  POSITION_ERRORS = (3,)  the UAVs' GNSS errors: standard_normal((2, K + 1, N, 2)) (sim.sensor_errors)
  CLOCK_OFFSETS = (4,)    the receivers' clock offsets: standard_normal((K + 1, N)) (sim.sensor_errors)
  REFERENCE_TOA = (5,)    the reference emitter's TOA noise: standard_normal((K, N))
  EMITTER_ACCELERATION = (6,)  a moving emitter's accelerations: standard_normal((K, 2)), in units of
                    [emitter] acceleration_std, the one of step k held over the interval before it

A new random quantity takes a new suffix, so the existing streams, and every result that
depends on them, stay as they are.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

TOA_NOISE: tuple[int, ...] = ()
PARTICLES: tuple[int, ...] = (1,)
OUTLIERS: tuple[int, ...] = (2,)
POSITION_ERRORS: tuple[int, ...] = (3,)
CLOCK_OFFSETS: tuple[int, ...] = (4,)
REFERENCE_TOA: tuple[int, ...] = (5,)
EMITTER_ACCELERATION: tuple[int, ...] = (6,)


def stream(seed: int, run_index: int, key: tuple[int, ...] = TOA_NOISE) -> np.random.Generator:
    """Run m's generator for the purpose `key` (one of the suffixes above)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(int(run_index), *key)))


def standard_normals(seed: int, run_indices: np.ndarray | Sequence[int], shape: tuple[int, ...]) -> np.ndarray:
    """The TOA_NOISE streams' first standard normal draws of the given runs, (M, *shape).

    Row i is stream(seed, run_indices[i]).standard_normal(shape), bit for bit; the streams'
    PCG64 states are computed for all runs at once (_pcg64_states) and loaded into one
    generator in turn, which is several times faster than building a SeedSequence and a
    Generator per run.
    """
    run_indices = np.asarray(run_indices, dtype=np.int64)
    out = np.empty((len(run_indices), *shape))
    small = (run_indices >= 0) & (run_indices < 2**32)  # spawn keys of one 32-bit word
    bit_gen = np.random.PCG64()
    gen = np.random.Generator(bit_gen)
    for row, (state, inc) in zip(np.flatnonzero(small), _pcg64_states(seed, run_indices[small])):
        bit_gen.state = {
            "bit_generator": "PCG64",
            "state": {"state": state, "inc": inc},
            "has_uint32": 0,
            "uinteger": 0,
        }
        gen.standard_normal(out=out[row])
    for row in np.flatnonzero(~small):
        stream(seed, int(run_indices[row])).standard_normal(out=out[row])
    return out


def uniforms(
    seed: int, run_indices: np.ndarray | Sequence[int], key: tuple[int, ...], shape: tuple[int, ...]
) -> np.ndarray:
    """stream(seed, m, key).random(shape) of the given runs, (M, *shape)."""
    draws = [stream(seed, m, key).random(shape) for m in run_indices]
    return np.stack(draws) if draws else np.zeros((0, *shape))


def normals(
    seed: int, run_indices: np.ndarray | Sequence[int], key: tuple[int, ...], shape: tuple[int, ...]
) -> np.ndarray:
    """stream(seed, m, key).standard_normal(shape) of the given runs, (M, *shape)."""
    draws = [stream(seed, int(m), key).standard_normal(shape) for m in run_indices]
    return np.stack(draws) if draws else np.zeros((0, *shape))


# numpy's SeedSequence (pool of 4 uint32 words) and PCG64 seeding, constants as in numpy.
_INIT_A, _MULT_A, _INIT_B, _MULT_B = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
_MIX_MULT_L, _MIX_MULT_R, _MASK32 = 0xCA01F9DD, 0x4973F715, 0xFFFFFFFF
_PCG_MULT, _MASK128 = (2549297995355413924 << 64) + 4865540595714422341, (1 << 128) - 1


def _pcg64_states(seed: int, runs: np.ndarray) -> list[tuple[int, int]]:
    """(state, inc) of PCG64(SeedSequence(seed, spawn_key=(m,))) for runs m (M,) < 2^32.

    SeedSequence's entropy mixing and generate_state(4, uint64), evaluated on
    uint32 arrays over all runs at once (the hash constants evolve the same for
    every run); then PCG64's seeding: inc = 2 initseq + 1, state = (inc + initstate) a + inc.
    """
    u32 = np.uint32

    def hashmix(value, h):
        value = value ^ u32(h)
        h = (h * _MULT_A) & _MASK32
        value = value * u32(h)
        return value ^ (value >> u32(16)), h

    def mix(x, y):
        res = u32(_MIX_MULT_L) * x - u32(_MIX_MULT_R) * y
        return res ^ (res >> u32(16))

    seed_words = [(seed >> (32 * i)) & _MASK32 for i in range(max(1, (int(seed).bit_length() + 31) // 32))]
    seed_words += [0] * (4 - len(seed_words))  # padded to the pool size, as there is a spawn key
    entropy = [np.full(len(runs), w, dtype=u32) for w in seed_words] + [runs.astype(u32)]
    with np.errstate(over="ignore"):  # arithmetic mod 2^32 is the point
        h, pool = _INIT_A, []
        for i in range(4):
            v, h = hashmix(entropy[i], h)
            pool.append(v)
        for src in range(4):
            for dst in range(4):
                if src != dst:
                    v, h = hashmix(pool[src], h)
                    pool[dst] = mix(pool[dst], v)
        for src in range(4, len(entropy)):
            for dst in range(4):
                v, h = hashmix(entropy[src], h)
                pool[dst] = mix(pool[dst], v)
        h, words = _INIT_B, []
        for i in range(8):
            v = pool[i % 4] ^ u32(h)
            h = (h * _MULT_B) & _MASK32
            v = v * u32(h)
            words.append((v ^ (v >> u32(16))).astype(np.uint64))
    w64 = [(words[2 * i] | (words[2 * i + 1] << np.uint64(32))).tolist() for i in range(4)]
    out = []
    for s_hi, s_lo, i_hi, i_lo in zip(*w64):
        inc = ((((i_hi << 64) | i_lo) << 1) | 1) & _MASK128
        out.append(((((inc + ((s_hi << 64) | s_lo)) & _MASK128) * _PCG_MULT + inc) & _MASK128, inc))
    return out
