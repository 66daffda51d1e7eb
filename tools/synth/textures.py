"""Procedural textures: tiling surface patterns for the house, printed labels for the objects.

Every texture is an SxSx3 uint8 tile (labels are wider: one wrap around a can, or four box
faces side by side). Patterns mix several spatial scales, because flat colour gives depth-free
odometry nothing to hold on to and an embedding nothing to learn from.
"""

from __future__ import annotations

import colorsys

import numpy as np

TILE = 256


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(h % 1.0, s, v)) * 255.0


def value_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Smooth tiling noise in [0, 1] (size x size) from a ``cells`` x ``cells`` lattice."""
    lattice = rng.random((cells, cells))
    x = np.arange(size) * cells / size
    i0 = np.floor(x).astype(int)
    f = x - i0
    f = f * f * (3 - 2 * f)
    i1 = (i0 + 1) % cells
    rows = lattice[i0] * (1 - f)[:, None] + lattice[i1] * f[:, None]
    return rows[:, i0] * (1 - f)[None, :] + rows[:, i1] * f[None, :]


def fractal_noise(rng: np.random.Generator, size: int = TILE) -> np.ndarray:
    """Noise summed over four octaves, normalised to [0, 1]."""
    total = sum(value_noise(rng, size, c) / (i + 1) for i, c in enumerate((4, 8, 16, 32)))
    return (total - total.min()) / (np.ptp(total) + 1e-9)


def _jittered_dots(rng: np.random.Generator, x, y, cells: int) -> np.ndarray:
    """Dots on a jittered grid (one per cell, random offset and size): a print with no period."""
    cx = (
        np.floor(x * cells)
        + 0.5
        + rng.uniform(-0.3, 0.3, (cells, cells))[
            (np.floor(y * cells) % cells).astype(int), (np.floor(x * cells) % cells).astype(int)
        ]
    ) / cells
    cy = (
        np.floor(y * cells)
        + 0.5
        + rng.uniform(-0.3, 0.3, (cells, cells))[
            (np.floor(y * cells) % cells).astype(int), (np.floor(x * cells) % cells).astype(int)
        ]
    ) / cells
    radius = (
        rng.uniform(0.08, 0.22, (cells, cells))[
            (np.floor(y * cells) % cells).astype(int), (np.floor(x * cells) % cells).astype(int)
        ]
        / cells
    )
    return (np.hypot(x - cx, y - cy) < radius).astype(float)


def _rows_of_random_width(rng: np.random.Generator, t: np.ndarray, count: int) -> np.ndarray:
    """Index of the band each coordinate in [0, 1) falls in, bands of uneven width."""
    edges = np.cumsum(rng.uniform(0.6, 1.4, count))
    return np.searchsorted(edges / edges[-1], t, side="right")


def surface_texture(rng: np.random.Generator, kind: str) -> np.ndarray:
    """A tiling tile for a house surface of ``kind`` (wall, floor, wood, fabric, metal, ceiling).

    Within a tile nothing repeats: a regular print would let image alignment lock onto the
    wrong period, which real walls and floors rarely invite.
    """
    hue = rng.random()
    noise = fractal_noise(rng)
    y, x = np.mgrid[0:TILE, 0:TILE] / TILE
    if kind == "floor":
        if rng.random() < 0.5:  # planks of uneven width, staggered ends, each its own shade
            row = _rows_of_random_width(rng, y, 6)
            offset = rng.random(7)[row]
            plank = _rows_of_random_width(rng, (x + offset) % 1.0, 3) + 3 * row
            shade_of = rng.uniform(0.75, 1.05, 40)[plank]
            seam = (np.abs(np.diff(row, axis=0, prepend=row[:1])) > 0) | (
                np.abs(np.diff(plank, axis=1, prepend=plank[:, :1])) > 0
            )
            grain = 0.12 * np.sin(2 * np.pi * (x * 5 + noise * 3 + offset))
            shade = shade_of * (0.8 + grain) - 0.35 * seam
            base = _hsv(0.07 + 0.05 * rng.random(), 0.5, 0.75)
        else:  # tiles: a regular grout grid, but every tile mottled differently
            grout = ((x * 4) % 1 < 0.04) | ((y * 4) % 1 < 0.04)
            tile = (np.floor(x * 4) + 4 * np.floor(y * 4)).astype(int)
            shade = rng.uniform(0.8, 1.0, 16)[tile] + 0.2 * noise - 0.45 * grout
            base = _hsv(hue, 0.2 * rng.random(), 0.8)
    elif kind == "wall":
        if rng.random() < 0.5:
            band = _rows_of_random_width(rng, x, int(rng.integers(5, 12)))
            stripes = 0.12 * (band % 2)
            shade = 0.8 + stripes + 0.2 * noise
        else:
            shade = 0.8 + 0.2 * noise - 0.2 * _jittered_dots(rng, x, y, int(rng.integers(8, 14)))
        base = _hsv(hue, 0.15 + 0.3 * rng.random(), 0.85)
    elif kind == "wood":
        rings = np.sin(2 * np.pi * (y * 6 + 1.5 * noise))
        shade = 0.75 + 0.2 * rings
        base = _hsv(0.06 + 0.06 * rng.random(), 0.55, 0.35 + 0.4 * rng.random())
    elif kind == "fabric":
        weave = 0.1 * np.sin(2 * np.pi * x * 64) * np.sin(2 * np.pi * y * 64)
        shade = 0.7 + weave + 0.3 * noise
        base = _hsv(hue, 0.5, 0.6)
    elif kind == "metal":
        brushed = value_noise(rng, TILE, 64)[:, :1].repeat(TILE, 1)
        shade = 0.75 + 0.15 * brushed + 0.15 * noise
        base = _hsv(hue, 0.08, 0.8)
    else:  # ceiling and anything plain: blotches so it is never flat
        shade = 0.85 + 0.15 * noise
        base = _hsv(hue, 0.05, 0.9)
    return np.clip(base * shade[..., None], 0, 255).astype(np.uint8)


def label_texture(rng: np.random.Generator, width: int = 2 * TILE) -> np.ndarray:
    """A printed product label (TILE x ``width``): colour bands, a logo and lines of "text"."""
    h, w = TILE, width
    k = h // 128  # feature sizes were designed on a 128-pixel-high label
    base_hue = rng.random()
    img = np.empty((h, w, 3))
    img[:] = _hsv(base_hue, 0.6 + 0.4 * rng.random(), 0.5 + 0.5 * rng.random())
    y, x = np.mgrid[0:h, 0:w]
    for _ in range(rng.integers(1, 4)):
        y0 = rng.integers(0, h - 10)
        band = (y >= y0) & (y < y0 + k * rng.integers(6, 30))
        img[band] = _hsv(base_hue + rng.uniform(0.2, 0.8), rng.random(), rng.uniform(0.3, 1.0))
    for _ in range(rng.integers(1, 3)):
        cx, cy = rng.integers(0, w), rng.integers(h // 4, 3 * h // 4)
        rx, ry = rng.integers(8, 28), k * rng.integers(10, 30)
        logo = ((x - cx) / rx) ** 2 + ((y - cy) / ry) ** 2 < 1
        img[logo] = _hsv(rng.random(), 0.9, rng.uniform(0.6, 1.0))
    ink = _hsv(0, 0, 0.05) if img[..., :].mean() > 110 else _hsv(0, 0, 0.97)
    for row in range(rng.integers(2, 5)):
        ty = rng.integers(0, h - 6 * k)
        tx = 0
        while tx < w:
            word = rng.integers(4, 16)
            if rng.random() < 0.7:
                img[ty : ty + k * (4 + row % 2), tx : tx + word] = ink
            tx += word + rng.integers(3, 8)
    return img.astype(np.uint8)


def similar_label(rng: np.random.Generator, label: np.ndarray) -> np.ndarray:
    """A near-copy of ``label``: the same design with its dominant colour shifted (a "flavour")."""
    out = label.astype(np.float64)
    dominant = np.median(label.reshape(-1, 3), axis=0)
    close = np.linalg.norm(out - dominant, axis=-1) < 40
    shift = _hsv(rng.random(), 0.7, 0.8)
    out[close] = 0.3 * out[close] + 0.7 * shift
    return out.astype(np.uint8)


def solid_texture(rgb: tuple[float, float, float], rng: np.random.Generator) -> np.ndarray:
    """A near-uniform tile of colour ``rgb`` (0..255) with faint noise, for caps and glass."""
    shade = 0.9 + 0.1 * fractal_noise(rng)
    return np.clip(np.array(rgb) * shade[..., None], 0, 255).astype(np.uint8)
