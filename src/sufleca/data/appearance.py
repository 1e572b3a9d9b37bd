"""Procedural appearance of objects: colour families, palettes, brightness patterns, texture atlases.

A part of a procedural object (``data.procedural``) has a colour family (wood, paint, metal, ...);
``colour_mesh`` draws one colour per part from its family and paints the mesh with vertex colours
or a texture atlas of patterned tiles (box-projected UVs). ``pattern`` is also the texture of the
synthetic rooms' surfaces (``data.synthetic``).
"""

from __future__ import annotations

import colorsys
import math

import numpy as np

from ..errors import InputError
from ..render.mesh import Mesh

# colour families of parts: each gives a range of colours (``family_color``) and of patterns
FAMILIES = ("wood", "paint", "metal", "dark", "fabric", "white", "screen", "leather")


def hsv_rgb(h: float, s: float, v: float) -> np.ndarray:
    """(3,) float RGB in [0, 255] of the HSV colour (h wraps around, s and v in [0, 1])."""
    return np.array(colorsys.hsv_to_rgb(h % 1.0, s, v)) * 255


def family_color(family: str, rng: np.random.Generator) -> tuple[int, int, int]:
    """An RGB colour (0-255) of the colour family ``family`` (one of ``FAMILIES``), drawn from ``rng``."""
    if family == "wood":
        h, s, v = rng.uniform(0.05, 0.11), rng.uniform(0.35, 0.7), rng.uniform(0.3, 0.85)
    elif family == "paint":
        h, s, v = rng.uniform(0, 1), rng.uniform(0.05, 0.65), rng.uniform(0.35, 0.95)
    elif family == "metal":
        h, s, v = rng.uniform(0.5, 0.65), rng.uniform(0.0, 0.08), rng.uniform(0.55, 0.85)
    elif family == "dark":
        h, s, v = rng.uniform(0, 1), rng.uniform(0.0, 0.25), rng.uniform(0.08, 0.25)
    elif family == "fabric":
        h, s, v = rng.uniform(0, 1), rng.uniform(0.1, 0.6), rng.uniform(0.25, 0.85)
    elif family == "white":
        h, s, v = rng.uniform(0, 1), rng.uniform(0.0, 0.06), rng.uniform(0.82, 0.97)
    elif family == "screen":
        h, s, v = rng.uniform(0.55, 0.7), rng.uniform(0.1, 0.4), rng.uniform(0.03, 0.12)
    elif family == "leather":
        h, s, v = rng.uniform(0.02, 0.1), rng.uniform(0.3, 0.75), rng.uniform(0.12, 0.55)
    else:  # pragma: no cover - internal vocabulary
        raise InputError(f"unknown colour family {family!r}")
    r, g, b = colorsys.hsv_to_rgb(h, s, v)
    return round(r * 255), round(g * 255), round(b * 255)


def value_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """(size,size) smooth noise in [0,1]: bilinear interpolation of a random (cells+1)^2 grid."""
    grid = rng.uniform(0, 1, (cells + 1, cells + 1))
    x = np.linspace(0, cells, size, endpoint=False)
    i = x.astype(int)
    f = x - i
    f = f * f * (3 - 2 * f)
    a = grid[i][:, i] * (1 - f)[None, :] + grid[i][:, i + 1] * f[None, :]
    b = grid[i + 1][:, i] * (1 - f)[None, :] + grid[i + 1][:, i + 1] * f[None, :]
    return a * (1 - f)[:, None] + b * f[:, None]


def pattern(kind: str, rng: np.random.Generator, size: int = 64) -> np.ndarray:
    """A (size,size) float32 brightness pattern around 1 (range about 0.7..1.2).

    kind: "wood" (grain), "fabric" (weave + noise), "noise" (blotches), "stripes", "checker",
    "brushed" (streaks), "plain" (faint noise).
    """
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64) / size
    if kind == "wood":
        warp = value_noise(rng, size, 4)
        freq = rng.uniform(6, 18)
        p = 0.5 + 0.5 * np.sin(2 * np.pi * (freq * yy + 2.5 * warp))
        p = 0.85 + 0.25 * p ** 3 + 0.05 * value_noise(rng, size, 16)
    elif kind == "fabric":
        n = int(rng.integers(12, 32))
        weave = 0.5 + 0.25 * (np.sin(2 * np.pi * n * xx) + np.sin(2 * np.pi * n * yy))
        p = 0.88 + 0.12 * weave + 0.1 * (value_noise(rng, size, 6) - 0.5)
    elif kind == "noise":
        p = 0.8 + 0.35 * value_noise(rng, size, int(rng.integers(3, 9)))
    elif kind == "stripes":
        n = int(rng.integers(3, 10))
        ang = rng.uniform(0, np.pi)
        t = xx * math.cos(ang) + yy * math.sin(ang)
        p = np.where(np.sin(2 * np.pi * n * t) > 0, 1.12, 0.85)
    elif kind == "checker":
        n = int(rng.integers(2, 8))
        p = np.where(((xx * n).astype(int) + (yy * n).astype(int)) % 2 == 0, 1.12, 0.86)
    elif kind == "brushed":
        p = 0.92 + 0.16 * value_noise(rng, size, 32)[:, :1].repeat(size, 1) + 0.04 * value_noise(rng, size, 8)
    elif kind == "plain":
        p = 0.95 + 0.08 * value_noise(rng, size, 5)
    else:
        raise InputError(f"pattern: unknown kind {kind!r}")
    return p.astype(np.float32)


FAMILY_PATTERNS = {
    "wood": ("wood", "wood", "noise"), "paint": ("plain", "noise", "stripes"), "metal": ("brushed", "plain"),
    "dark": ("plain", "noise"), "fabric": ("fabric", "noise", "stripes", "checker"), "white": ("plain", "noise"),
    "screen": ("plain",), "leather": ("noise", "plain"),
}


def textured_mesh(V: np.ndarray, F: np.ndarray, face_keys: np.ndarray, *, keys: list[str],
                   palette: dict[str, tuple[int, int, int]], families: dict[str, str],
                   rng: np.random.Generator, name: str, tile: int = 64) -> Mesh:
    """Box-projected UVs into a texture atlas with one patterned tile per palette key."""
    nk = len(keys)
    cols = math.ceil(math.sqrt(nk))
    rows = math.ceil(nk / cols)
    atlas = np.zeros((rows * tile, cols * tile, 3), dtype=np.uint8)
    for k, key in enumerate(keys):
        r, c = divmod(k, cols)
        kind = FAMILY_PATTERNS[families[key]][int(rng.integers(len(FAMILY_PATTERNS[families[key]])))]
        pat = pattern(kind, rng, tile)
        atlas[r * tile:(r + 1) * tile, c * tile:(c + 1) * tile] = np.clip(
            pat[..., None] * np.asarray(palette[key], np.float32), 0, 255).astype(np.uint8)
    tri = V[F]  # (F,3,3)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    dom = np.argmax(np.abs(normals), axis=1)
    plane_axes = np.array([[2, 1], [0, 2], [0, 1]])  # projection axes for dominant x, y, z
    uv = np.zeros((len(F), 3, 2))
    key_index = {k: i for i, k in enumerate(keys)}
    fk = np.array([key_index[k] for k in face_keys])
    pad = 3.0 / tile
    for k in range(nk):
        sel = fk == k
        if not np.any(sel):
            continue
        pts = tri[sel].reshape(-1, 3)
        lo, hi = pts.min(0), pts.max(0)
        span = np.maximum(hi - lo, 1e-6)
        ax = plane_axes[dom[sel]]  # (n,2)
        a = np.take_along_axis(tri[sel], ax[:, None, :].repeat(3, 1), axis=2)  # (n,3,2)
        lo2 = lo[ax][:, None, :]
        span2 = span[ax][:, None, :]
        local = (a - lo2) / span2
        r, c = divmod(k, cols)
        u = (c + pad + local[..., 0] * (1 - 2 * pad)) / cols
        v_img = (r + pad + local[..., 1] * (1 - 2 * pad)) / rows  # from the image's top row
        uv[sel] = np.stack([u, 1.0 - v_img], axis=-1)  # Mesh.uv has v up
    verts = tri.reshape(-1, 3)
    faces = np.arange(len(verts)).reshape(-1, 3)
    return Mesh(vertices=verts, faces=faces, uv=uv.reshape(-1, 2), texture=atlas, up_axis="+y", name=name)


def colour_mesh(V: np.ndarray, F: np.ndarray, face_keys: np.ndarray, *, families: dict[str, str],
                rng: np.random.Generator, textured: bool, name: str) -> Mesh:
    """The mesh (V,3) / (F,3) coloured per part: ``face_keys`` (F,) names each face's part, whose
    colour family is ``families[key]``; one colour per part drawn from ``rng`` (in sorted key
    order), as vertex colours or, ``textured``, as a patterned tile of a texture atlas
    (``textured_mesh``)."""
    keys = sorted(set(face_keys.tolist()))
    palette = {k: family_color(families[k], rng) for k in keys}
    if textured:
        return textured_mesh(V, F, face_keys, keys=keys, palette=palette, families=families, rng=rng, name=name)
    colors = np.zeros((len(V), 3), dtype=np.uint8)
    for k in keys:
        colors[np.unique(F[face_keys == k])] = palette[k]
    return Mesh(vertices=V, faces=F, vertex_colors=colors, up_axis="+y", name=name)
