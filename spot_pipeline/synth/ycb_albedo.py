"""Procedural colour for the untextured YCB meshes: printed packages, bottles, fruit, balls, metal, toys.

Deterministic per object name; every albedo maps object-frame points (N, 3) to RGB (N, 3) in [0, 1].
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable

import numpy as np
import trimesh

from spot_pipeline.synth.meshes import GLAZE, MATTE, METAL, PLASTIC, Albedo, Material
from spot_pipeline.synth.texture import printed_text, value_noise


def _seed(name: str) -> int:
    # hashlib, not hash(): Python salts str hashes per process and the colours must be reproducible.
    return int.from_bytes(hashlib.sha256(name.encode()).digest()[:4], "little")


def _blob(u: np.ndarray, v: np.ndarray, centre, radii, wobble: np.ndarray) -> np.ndarray:
    """1 inside a logo-like ellipse whose edge is roughened by `wobble` (values in [0, 1])."""
    d = ((u - centre[0]) / radii[0]) ** 2 + ((v - centre[1]) / radii[1]) ** 2
    return (d + 0.5 * (wobble - 0.5) < 1.0).astype(float)


def _mix(colour: np.ndarray, other, mask: np.ndarray) -> np.ndarray:
    return colour * (1 - mask[:, None]) + np.asarray(other, float) * mask[:, None]


def _hue(rng: np.random.Generator, saturation=(0.55, 0.9), value=(0.55, 0.95)) -> np.ndarray:
    """A random saturated colour (HSV → RGB)."""
    h, s, v = rng.uniform(0, 1), rng.uniform(*saturation), rng.uniform(*value)
    k = (np.array([5.0, 3.0, 1.0]) + h * 6) % 6
    return v - v * s * np.clip(np.minimum(k, 4 - k), 0, 1)


def _grain(p: np.ndarray, seed: int, scale: float = 120.0, amount: float = 0.12) -> np.ndarray:
    """Brightness factor (N, 1) around 1: print and scan unevenness."""
    return (1 - amount / 2 + amount * value_noise(p, scale, seed=seed))[:, None]


def _printed(dims: dict, seed: int, rng: np.random.Generator, box: bool) -> Albedo:
    """A printed package: coloured body, a stripe, a logo blob and lines of text; metal rims on a can."""
    h, r, hx, hy = dims["height"], dims["radius"], dims["half_x"], dims["half_y"]
    base, accent, ink = (
        _hue(rng),
        _hue(rng, value=(0.8, 1.0)),
        np.array([0.06, 0.05, 0.05]) + rng.uniform(0, 0.1),
    )
    logo = np.array([0.96, 0.95, 0.92]) if rng.uniform() < 0.5 else _hue(rng)
    stripe_z, logo_u = rng.uniform(0.6, 0.8) * h, rng.uniform(-0.3, 0.3)

    def albedo(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, float)
        z = p[:, 2]
        if box:
            on_x = np.abs(p[:, 0]) / hx > np.abs(p[:, 1]) / hy  # which face: its own in-plane coordinate
            u = np.where(on_x, p[:, 1] * np.sign(p[:, 0]), -p[:, 0] * np.sign(p[:, 1]))
            half = np.where(on_x, hy, hx)
        else:
            u = np.arctan2(p[:, 1], p[:, 0]) * r  # arc length around the can
            half = np.full(len(p), np.pi * r / 2)
        colour = np.tile(base, (len(p), 1))
        colour = _mix(colour, accent, (np.abs(z - stripe_z) < 0.06 * h).astype(float))
        wobble = value_noise(p, 90.0, seed=seed + 1)
        colour = _mix(colour, logo, _blob(u, z, (logo_u * half, 0.5 * h), (0.45 * half, 0.1 * h), wobble))
        text = (z > 0.14 * h) & (z < 0.36 * h) & (np.abs(u) < 0.8 * half)
        colour = _mix(colour, ink, printed_text(u, z, seed=seed + 2, glyph_m=0.0032) * text)
        if not box:
            rim = (z < 0.07 * h) | (z > 0.93 * h)
            colour = _mix(colour, [0.74, 0.75, 0.77], rim.astype(float))
        return colour * _grain(p, seed + 3)

    return albedo


def _bottle(dims: dict, seed: int, rng: np.random.Generator) -> Albedo:
    """A plastic bottle: body colour, a cap, a pale label band with a logo and text."""
    h, r = dims["height"], dims["radius"]
    body, cap, label = _hue(rng), _hue(rng), np.array([0.95, 0.94, 0.9])
    band = (rng.uniform(0.2, 0.3) * h, rng.uniform(0.55, 0.65) * h)

    def albedo(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, float)
        z, u = p[:, 2], np.arctan2(p[:, 1], p[:, 0]) * r * 0.7
        colour = _mix(np.tile(body, (len(p), 1)), cap, (z > 0.86 * h).astype(float))
        on_label = (z > band[0]) & (z < band[1])
        colour = _mix(colour, label, on_label.astype(float))
        mid = (band[0] + band[1]) / 2
        wobble = value_noise(p, 80.0, seed=seed + 1)
        colour = _mix(
            colour, body, _blob(u, z, (0.0, mid + 0.02 * h), (0.5 * r, 0.08 * h), wobble) * on_label
        )
        text = on_label & (z < mid - 0.04 * h)
        colour = _mix(colour, [0.08, 0.08, 0.1], printed_text(u, z, seed=seed + 2, glyph_m=0.0028) * text)
        return colour * _grain(p, seed + 3, amount=0.08)

    return albedo


# Fruit: (main colour, blotch colour, speck colour), from photos of the YCB fruit.
_FRUIT = {
    "banana": ([0.93, 0.8, 0.22], [0.7, 0.72, 0.2], [0.35, 0.22, 0.1]),
    "strawberry": ([0.78, 0.08, 0.1], [0.58, 0.04, 0.08], [0.95, 0.85, 0.45]),
    "apple": ([0.72, 0.08, 0.1], [0.88, 0.65, 0.2], [0.95, 0.9, 0.6]),
    "lemon": ([0.97, 0.87, 0.25], [0.88, 0.82, 0.18], [0.8, 0.7, 0.2]),
    "peach": ([0.96, 0.62, 0.32], [0.82, 0.25, 0.18], [0.9, 0.7, 0.4]),
    "pear": ([0.72, 0.8, 0.3], [0.9, 0.82, 0.3], [0.45, 0.4, 0.2]),
    "orange": ([0.96, 0.55, 0.1], [0.9, 0.45, 0.06], [0.8, 0.4, 0.05]),
    "plum": ([0.32, 0.08, 0.28], [0.18, 0.04, 0.2], [0.55, 0.45, 0.6]),
}


def _fruit(word: str, seed: int) -> Albedo:
    """Smooth blotchy colour with fine specks (seeds, pores)."""
    main, blotch, speck = (np.asarray(c, float) for c in _FRUIT[word])

    def albedo(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, float)
        colour = _mix(
            np.tile(main, (len(p), 1)), blotch, np.clip(value_noise(p, 35.0, seed=seed) * 1.6 - 0.5, 0, 1)
        )
        colour = _mix(colour, speck, (value_noise(p, 400.0, seed=seed + 1, octaves=1) > 0.8).astype(float))
        return colour * _grain(p, seed + 2, scale=60.0, amount=0.1)

    return albedo


def _ball(word: str, seed: int, dims: dict) -> Albedo:
    """Balls: patches (soccer), a seam (tennis, baseball, softball) or plain (racquet, golf)."""
    colours = {
        "mini_soccer_ball": ([0.95, 0.95, 0.95], [0.08, 0.08, 0.1]),
        "softball": ([0.93, 0.92, 0.7], [0.75, 0.15, 0.12]),
        "baseball": ([0.95, 0.94, 0.9], [0.8, 0.12, 0.12]),
        "tennis_ball": ([0.82, 0.9, 0.25], [0.97, 0.97, 0.95]),
        "racquetball": ([0.15, 0.3, 0.8], [0.1, 0.22, 0.65]),
        "golf_ball": ([0.97, 0.97, 0.96], [0.85, 0.85, 0.85]),
    }
    main, mark = (np.asarray(c, float) for c in colours.get(word, ([0.9, 0.3, 0.2], [0.95, 0.95, 0.95])))

    def albedo(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, float)
        centre = p - [0.0, 0.0, dims["height"] / 2]
        d = centre / np.maximum(
            np.linalg.norm(centre, axis=1, keepdims=True), 1e-9
        )  # direction from the middle
        if word == "mini_soccer_ball":
            mask = value_noise(d, 3.0, seed=seed, octaves=1) > 0.62
        elif word in ("softball", "baseball", "tennis_ball"):
            seam = d[:, 2] - 0.6 * np.sin(
                2 * np.arctan2(d[:, 1], d[:, 0])
            )  # a closed wavy curve round the ball
            mask = np.abs(seam) < (0.04 if word != "tennis_ball" else 0.07)
        else:
            mask = value_noise(p, 500.0, seed=seed, octaves=1) > 0.75
        return _mix(np.tile(main, (len(p), 1)), mark, mask.astype(float)) * _grain(p, seed + 1, amount=0.08)

    return albedo


def _metal(dims: dict, seed: int, words: list[str]) -> Albedo:
    """Metal: brushed streaks along the long axis, darker tarnish, a stamped mark; a brass padlock, a glass
    skillet lid in a steel rim."""
    body = np.array([0.78, 0.62, 0.3]) if "padlock" in words else np.array([0.7, 0.71, 0.73])
    hx, hy, h = dims["half_x"], dims["half_y"], dims["height"]

    def albedo(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, float)
        streaks = value_noise(p * [0.05, 1.0, 1.0], 900.0, seed=seed, octaves=1)  # long along x
        colour = body * (0.88 + 0.2 * streaks)[:, None]
        tarnish = np.clip(value_noise(p, 60.0, seed=seed + 1) * 2 - 1.2, 0, 1)
        colour = _mix(colour, body * 0.55, tarnish)
        if "skillet" in words:
            glass = np.linalg.norm(p[:, :2], axis=1) < 0.85 * min(hx, hy)
            colour = _mix(colour, [0.22, 0.24, 0.27], glass.astype(float))
        stamp = (p[:, 2] > 0.6 * h) & (np.abs(p[:, 0] + 0.4 * hx) < 0.25 * hx) & (np.abs(p[:, 1]) < 0.5 * hy)
        marks = printed_text(p[:, 0], p[:, 1], seed=seed + 2, glyph_m=0.0022)
        return _mix(colour, body * 0.35, marks * stamp)

    return albedo


def _two_tone(dims: dict, seed: int, rng: np.random.Generator, kind: str) -> Albedo:
    """Tools, dishes, toys, wood, sponges: a body colour; for tools a coloured handle half, for wood grain."""
    steel = np.array([0.7, 0.71, 0.73])
    if kind == "dish":
        body = np.array([0.72, 0.1, 0.08]) if rng.uniform() < 0.5 else _hue(rng)
    elif kind == "wood":
        body = np.array([0.78, 0.6, 0.38])
    elif kind == "sponge":
        body = np.array([0.95, 0.8, 0.25])
    else:
        body = _hue(rng, saturation=(0.7, 1.0), value=(0.7, 1.0))
    handle = _hue(rng, value=(0.3, 0.8))
    h, size = dims["height"], 2 * max(dims["half_x"], dims["half_y"], dims["height"] / 2)

    def albedo(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, float)
        colour = np.tile(body, (len(p), 1))
        if kind == "tool":
            colour = _mix(colour, steel, (p[:, 0] > 0.1 * dims["half_x"]).astype(float))
            colour = _mix(colour, handle, (p[:, 0] <= 0.1 * dims["half_x"]).astype(float))
        elif kind == "wood":
            rings = 0.5 + 0.5 * np.sin(260 * p[:, 0] + 6 * value_noise(p, 25.0, seed=seed))
            colour = _mix(colour, [0.58, 0.4, 0.22], (rings > 0.75).astype(float))
        elif kind == "sponge":
            colour = _mix(colour, [0.15, 0.45, 0.2], (p[:, 2] > 0.7 * h).astype(float))
            colour = colour * (0.8 + 0.3 * value_noise(p, 600.0, seed=seed, octaves=1))[:, None]
        elif kind == "dish":
            rim = (p[:, 2] > 0.94 * h).astype(float)
            colour = _mix(colour, np.minimum(body * 1.25, 1), rim)
        elif kind == "toy":  # patches of a second colour, a few per object whatever its size
            other = _hue(np.random.default_rng(seed + 5), saturation=(0.7, 1.0), value=(0.7, 1.0))
            patches = value_noise(p, 5.0 / size, seed=seed + 6, octaves=1) > 0.55
            colour = _mix(colour, other, patches.astype(float))
        return colour * _grain(p, seed + 1, scale=80.0, amount=0.1)

    return albedo


def _cube(dims: dict, seed: int, pips: bool) -> Albedo:
    """A die (white, black pips) or a puzzle cube (a 3 × 3 grid of coloured stickers per face)."""
    half = np.array([dims["half_x"], dims["half_y"], dims["height"] / 2])
    # White, yellow, red, orange, blue, green: one per face.
    stickers = np.array([[0.95] * 3, [0.98, 0.85, 0.1], [0.8, 0.1, 0.1], [0.98, 0.5, 0.1], [0.1, 0.3, 0.8]])
    stickers = np.vstack([stickers, [0.1, 0.6, 0.25]])
    # A die's six faces as pips on a 3 × 3 grid (cells 0-8, row by row).
    layouts = [{4}, {0, 8}, {0, 4, 8}, {0, 2, 6, 8}, {0, 2, 4, 6, 8}, {0, 2, 3, 5, 6, 8}]

    def albedo(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, float)
        q = (p - [0.0, 0.0, half[2]]) / half  # each coordinate in [-1, 1] on the cube
        axis = np.argmax(np.abs(q), axis=1)
        face = 2 * axis + (np.take_along_axis(q, axis[:, None], 1)[:, 0] < 0)
        a = np.take_along_axis(q, ((axis + 1) % 3)[:, None], 1)[:, 0]
        b = np.take_along_axis(q, ((axis + 2) % 3)[:, None], 1)[:, 0]
        ia, ib = np.clip(np.floor((a + 1) * 1.5), 0, 2), np.clip(np.floor((b + 1) * 1.5), 0, 2)
        fa, fb = (a + 1) * 1.5 - ia, (b + 1) * 1.5 - ib
        if pips:
            cell = (3 * ib + ia).astype(int)
            on = np.array([c in layouts[f] for c, f in zip(cell, face, strict=True)], dtype=bool)
            dot = on & ((fa - 0.5) ** 2 + (fb - 0.5) ** 2 < 0.09)
            return _mix(np.tile([0.95, 0.94, 0.9], (len(p), 1)), [0.05, 0.05, 0.06], dot.astype(float))
        gap = (np.minimum(fa, 1 - fa) < 0.06) | (np.minimum(fb, 1 - fb) < 0.06)
        return _mix(stickers[face], [0.04, 0.04, 0.05], gap.astype(float)) * _grain(p, seed, amount=0.06)

    return albedo


_KINDS: list[tuple[str, tuple[str, ...]]] = [
    ("can", ("can",)),
    ("box", ("box",)),
    ("bottle", ("bottle", "cleanser")),
    ("fruit", tuple(_FRUIT)),
    ("dish", ("bowl", "mug", "cups", "plate", "pitcher")),
    ("ball", ("ball", "softball", "baseball", "racquetball")),
    ("metal", ("fork", "spoon", "knife", "wrench", "chain", "padlock", "skillet")),
    ("tool", ("spatula", "screwdriver", "hammer", "clamp", "scissors", "drill", "marker")),
    ("wood", ("wood",)),
    ("sponge", ("sponge",)),
]
MATERIALS: dict[str, Material] = {
    "can": METAL,
    "box": MATTE,
    "bottle": PLASTIC,
    "fruit": MATTE,
    "dish": GLAZE,
    "ball": MATTE,
    "metal": METAL,
    "tool": PLASTIC,
    "wood": MATTE,
    "sponge": MATTE,
    "toy": PLASTIC,
}


def kind_of(words: list[str]) -> str:
    """What a YCB object is (can, box, bottle, fruit, dish, ball, metal, tool, wood, sponge or toy)."""
    for kind, keys in _KINDS:
        if any(w in keys for w in words):
            return kind
    return "toy"


def ycb_albedo(name: str, short: str, kind: str, dims: dict) -> Albedo:
    """A procedural albedo for a YCB object by its kind, deterministic in its name."""
    seed = _seed(name)
    rng = np.random.default_rng(seed)
    words = short.split("_")
    if kind in ("can", "box"):
        return _printed(dims, seed, rng, box=kind == "box")
    if kind == "bottle":
        return _bottle(dims, seed, rng)
    if kind == "fruit":
        return _fruit(next(w for w in words if w in _FRUIT), seed)
    if kind == "ball":
        return _ball(short, seed, dims)
    if kind == "metal":
        return _metal(dims, seed, words)
    if "dice" in words or "rubiks" in words:
        return _cube(dims, seed, pips="dice" in words)
    return _two_tone(dims, seed, rng, kind)


def paint_vertices(mesh: trimesh.Trimesh, albedo: Callable[[np.ndarray], np.ndarray]) -> None:
    """Vertex colours (uint8 RGBA) sampled from an albedo."""
    rgb = np.clip(albedo(mesh.vertices), 0, 1)
    mesh.visual = trimesh.visual.ColorVisuals(
        mesh, vertex_colors=np.c_[(rgb * 255).astype(np.uint8), np.full(len(rgb), 255, np.uint8)]
    )
