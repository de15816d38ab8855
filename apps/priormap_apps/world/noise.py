"""Deterministic procedural noise (hashed lattice value noise) for textures."""

from __future__ import annotations

import numpy as np

from priormap.typing import NDArrayF64, NDArrayI64

_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xBF58476D1CE4E5B9)
_M3 = np.uint64(0x94D049BB133111EB)


def _hash01(ix: NDArrayI64, iy: NDArrayI64, seed: NDArrayI64 | int) -> NDArrayF64:
    """A value in [0, 1) per integer lattice point (splitmix64 of the packed coordinates)."""
    h = ix.astype(np.uint64) * _M1
    h ^= iy.astype(np.uint64) * _M2 + (h >> np.uint64(29))
    h ^= np.asarray(seed).astype(np.uint64) * _M3
    h ^= h >> np.uint64(31)
    h *= _M2
    h ^= h >> np.uint64(27)
    out: NDArrayF64 = (h >> np.uint64(40)).astype(np.float64) * (1.0 / (1 << 24))
    return out


def value_noise(u: NDArrayF64, v: NDArrayF64, seed: NDArrayI64 | int) -> NDArrayF64:
    """Smooth value noise in [0, 1) with unit lattice spacing.

    Args:
        u: first coordinate, any shape.
        v: second coordinate, same shape.
        seed: an int or per-element seeds of the same shape.

    Returns:
        Noise of the same shape.
    """
    fu, fv = np.floor(u), np.floor(v)
    iu, iv = fu.astype(np.int64), fv.astype(np.int64)
    su, sv = u - fu, v - fv
    su = su * su * (3.0 - 2.0 * su)
    sv = sv * sv * (3.0 - 2.0 * sv)
    a = _hash01(iu, iv, seed)
    b = _hash01(iu + 1, iv, seed)
    c = _hash01(iu, iv + 1, seed)
    d = _hash01(iu + 1, iv + 1, seed)
    out: NDArrayF64 = (a + (b - a) * su) * (1 - sv) + (c + (d - c) * su) * sv
    return out


def fbm(u: NDArrayF64, v: NDArrayF64, seed: NDArrayI64 | int, octaves: int = 3) -> NDArrayF64:
    """Fractal sum of `octaves` value-noise layers (frequency x2, amplitude x0.5), in [0, 1)."""
    total = np.zeros(np.shape(u))
    amp, norm, freq = 1.0, 0.0, 1.0
    for k in range(octaves):
        total += amp * value_noise(u * freq, v * freq, np.asarray(seed) + 7919 * k)
        norm += amp
        amp *= 0.5
        freq *= 2.0
    out: NDArrayF64 = total / norm
    return out
