"""Procedural colour: smooth value noise over 3D positions, for objects, table and walls."""

from __future__ import annotations

import numpy as np


def _lattice(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    # Integer hash of lattice coordinates (wrapping uint64 arithmetic is intended).
    h = (ix.astype(np.uint64) * np.uint64(73856093)) ^ (iy.astype(np.uint64) * np.uint64(19349663))
    h ^= iz.astype(np.uint64) * np.uint64(83492791)
    h ^= np.uint64(seed * 2654435761 % (1 << 32))
    h = (h ^ (h >> np.uint64(13))) * np.uint64(1274126177)
    h ^= h >> np.uint64(16)
    return (h & np.uint64(0xFFFFFF)).astype(np.float64) / float(0xFFFFFF)


def value_noise(points: np.ndarray, scale: float, seed: int = 0, octaves: int = 2) -> np.ndarray:
    """Smooth noise in [0, 1] at points (N, 3) with features of about 1/scale metres."""
    points = np.asarray(points, dtype=np.float64)
    total = np.zeros(len(points))
    weight_sum = 0.0
    for octave in range(octaves):
        p = points * scale * (2**octave) + 1000.0
        base = np.floor(p).astype(np.int64)
        f = p - base
        f = f * f * (3 - 2 * f)  # smoothstep, so the noise has no creases
        value = np.zeros(len(points))
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    w = (
                        (f[:, 0] if dx else 1 - f[:, 0])
                        * (f[:, 1] if dy else 1 - f[:, 1])
                        * (f[:, 2] if dz else 1 - f[:, 2])
                    )
                    value += w * _lattice(
                        base[:, 0] + dx, base[:, 1] + dy, base[:, 2] + dz, seed + 17 * octave
                    )
        weight = 0.5**octave
        total += weight * value
        weight_sum += weight
    return total / weight_sum


def printed_text(u: np.ndarray, v: np.ndarray, seed: int = 0, glyph_m: float = 0.003) -> np.ndarray:
    """Print-like marks (N,) 0/1 on surface coordinates u, v (metres): lines of glyph-sized blocks.

    Lines are two glyphs tall with a gap between them; words are runs of glyphs with spaces; each
    glyph lights a random half of its 2 × 3 cells, like the strokes of small letters on a label.
    """
    u = np.asarray(u, np.float64) / glyph_m + 1000.0
    v = np.asarray(v, np.float64) / glyph_m + 1000.0
    line, row_in_line = np.divmod(np.floor(v).astype(np.int64), 3)
    glyph = np.floor(u).astype(np.int64)
    zero = np.zeros_like(glyph)
    space = _lattice(glyph, line, zero + 1, seed) < 0.22
    column, row = np.floor((u - glyph) * 2).astype(np.int64), np.floor((v - np.floor(v)) * 3).astype(np.int64)
    stroke = _lattice(glyph * 2 + column, (line * 3 + row_in_line) * 3 + row, zero + 2, seed) < 0.5
    short_line = _lattice(zero, line, zero + 3, seed) < 0.15
    return ((row_in_line < 2) & ~space & stroke & ~short_line).astype(np.float64)
