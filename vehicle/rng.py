"""A counter-free per-vehicle random stream (xorshift64*), so results do not depend on threads.

numba's global ``np.random`` state is per thread; with ``prange`` the draw order would depend on
scheduling. Each vehicle instead carries its own 64-bit state in its record, seeded from the trial
seed, which makes a batch byte-identical for the same seeds whatever the thread count.
"""

from __future__ import annotations

import math

import numpy as np

from vehicle.jit import jit

_MULT = np.uint64(0x2545F4914F6CDD1D)
_INV53 = 1.0 / 9007199254740992.0  # 2**-53


@jit(inline="always")
def next_u64(rec) -> np.uint64:
    x = rec.rng
    x ^= x >> np.uint64(12)
    x ^= x << np.uint64(25)
    x ^= x >> np.uint64(27)
    rec.rng = x
    return x * _MULT


@jit
def uniform(rec) -> float:
    """U(0, 1], never 0 so that log() is safe."""
    return (float(next_u64(rec) >> np.uint64(11)) + 1.0) * _INV53


@jit
def normal(rec) -> float:
    """Standard normal by Box-Muller, keeping the spare draw in the record."""
    if rec.rng_has_spare:
        rec.rng_has_spare = False
        return rec.rng_spare
    u1 = uniform(rec)
    u2 = uniform(rec)
    r = math.sqrt(-2.0 * math.log(u1))
    rec.rng_spare = r * math.sin(2.0 * math.pi * u2)
    rec.rng_has_spare = True
    return r * math.cos(2.0 * math.pi * u2)


def seed_state(seed: int, stream: int) -> np.uint64:
    """A non-zero 64-bit state from (seed, stream) by splitmix64, so nearby seeds differ fully."""
    z = (int(seed) * 0x9E3779B97F4A7C15 + int(stream) * 0xBF58476D1CE4E5B9 + 1) & (2**64 - 1)
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & (2**64 - 1)
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & (2**64 - 1)
    z ^= z >> 31
    return np.uint64(z or 1)


@jit
def _xorshift(x: np.uint64) -> np.uint64:
    x ^= x >> np.uint64(12)
    x ^= x << np.uint64(25)
    x ^= x >> np.uint64(27)
    return x


@jit
def normal_pair(state: np.uint64) -> tuple[float, float, np.uint64]:
    """Two independent standard normals from a bare 64-bit xorshift64* state, by Marsaglia's
    polar method (no trigonometry): a second stream in one record that leaves the record's main
    stream (``rng``) untouched. Returns (z0, z1, new state)."""
    x = state
    while True:
        x = _xorshift(x)
        u = 2.0 * (float((x * _MULT) >> np.uint64(11)) + 0.5) * _INV53 - 1.0
        x = _xorshift(x)
        v = 2.0 * (float((x * _MULT) >> np.uint64(11)) + 0.5) * _INV53 - 1.0
        r = u * u + v * v
        if 0.0 < r < 1.0:
            f = math.sqrt(-2.0 * math.log(r) / r)
            return u * f, v * f, x
