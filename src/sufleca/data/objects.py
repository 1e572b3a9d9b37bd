"""Object-centric training renders: one procedural object at a time, NOC-annotated (docs/method.md, Feature model).

docs/method.md, Feature model observes that a small CNN trained from scratch on renders of single objects learns NOCs
(median 0.069 on held-out objects in 30 CPU minutes), while the cluttered, occluded room crops of
``data.synthetic`` alone teach it little more than the up axis. These renders are the easy half
of the default model's curriculum; the room crops are the other half.

Each sample: a procedural object of a random category (shape seeds from the split's range,
``synthetic.SPLITS``), random per-axis scale, seen from a random azimuth (uniform), polar angle
and distance, with random roll, light and ambient, over a random cluttered background
(``synthetic.random_background``) and sometimes partly hidden by random occluder rectangles
(their pixels are unannotated). The render is cut like the training crops of room frames
(``train.crop_frame_object``): the square mask box with margin, grown by ``context``.
"""

from __future__ import annotations

import dataclasses
import math
import types
from typing import Any

import numpy as np

from ..config import ConfigBase, check_field
from ..geometry.transforms import rotation_about_axis
from ..render.views import look_at, view_direction
from ..types import Camera, Transform9D
from .appearance import hsv_rgb
from .dataset import CATEGORIES
from .noc import noc_from_points
from .procedural import make_object
from .synthetic import SPLITS, random_background


@dataclasses.dataclass(frozen=True)
class ObjectRenderConfig(ConfigBase):
    """Sampling of object-centric renders (angles in degrees).

    size: render side in pixels; polar_deg: camera polar angle from the object's up axis;
    distance: camera distance in units of the object's largest (scaled) extent; fov_deg: vertical
    field of view; scale_jitter: per-axis scale range; textured_probability: chance of a texture
    atlas instead of per-part colours; roll_deg: max absolute camera roll; ambient: light range;
    occluder_probability: chance of 1-3 occluder rectangles; min_object_pixels: renders whose
    object covers fewer pixels are redrawn; shapes_per_category: draw shapes from this many fixed
    seeds per category (each then seen from many views), or a fresh seed per render (None).
    """

    size: int = 224
    polar_deg: tuple[float, float] = (35.0, 95.0)
    distance: tuple[float, float] = (1.1, 2.2)
    fov_deg: tuple[float, float] = (40.0, 65.0)
    scale_jitter: tuple[float, float] = (0.85, 1.2)
    textured_probability: float = 0.3
    roll_deg: float = 4.0
    ambient: tuple[float, float] = (0.25, 0.6)
    occluder_probability: float = 0.3
    min_object_pixels: int = 400
    shapes_per_category: int | None = None

    def __post_init__(self) -> None:
        n = type(self).__name__
        check_field(self.size >= 32, n, "size", self.size, "must be >= 32")
        for name in ("polar_deg", "distance", "fov_deg", "scale_jitter", "ambient"):
            lo, hi = getattr(self, name)
            check_field(lo <= hi, n, name, (lo, hi), "needs min <= max")
        check_field(0 < self.polar_deg[0] and self.polar_deg[1] < 180, n, "polar_deg", self.polar_deg,
               "must lie in (0, 180)")
        check_field(self.distance[0] > 0.5, n, "distance", self.distance, "must be > 0.5 extents")
        check_field(self.shapes_per_category is None or self.shapes_per_category >= 1, n, "shapes_per_category",
               self.shapes_per_category, "must be >= 1 or None")
        check_field(0 <= self.occluder_probability <= 1, n, "occluder_probability", self.occluder_probability,
               "must be in [0, 1]")


def sample_object_render(renderer: Any, rng: np.random.Generator, split: str, *,
                         cfg: ObjectRenderConfig, shape: tuple[str, int] | None = None) -> types.SimpleNamespace:
    """One annotated render, as a frame-like namespace for ``train.crop_frame_object``.

    shape: ``(category, shape seed)`` to render that object (with a random palette, drawn from
    ``rng``) instead of drawing the category and seed from ``rng`` and the split.
    renderer: a ``render.Renderer`` of ``cfg.size`` x ``cfg.size``. Fields: rgb (S,S,3) uint8;
    depth (S,S) float32 metres (0 = background and occluders); noc (S,S,3) float32, NaN off the object and under occluders; masks / instance_gt (S,S) int32
    (1 = the object, visible and not occluded); camera, T_cam_from_cad (9D, with the random
    scale), mesh; objects: one entry with instance_id 1, category, symmetry.
    """
    lo, hi = SPLITS[split]
    S = cfg.size
    while True:
        appearance = None
        if shape is not None:
            category, seed = shape[0], int(shape[1])
            appearance = int(rng.integers(2**31))
        else:
            category = CATEGORIES[int(rng.integers(len(CATEGORIES)))]
            if cfg.shapes_per_category is None:
                seed = int(rng.integers(lo, hi))
            else:  # a fixed set of seeds spread over the split's range
                seed = lo + (int(rng.integers(cfg.shapes_per_category)) * 7919) % (hi - lo)
        obj = make_object(category, seed, appearance_seed=appearance,
                          textured=bool(rng.uniform() < cfg.textured_probability))
        mesh = obj.mesh
        scale = rng.uniform(*cfg.scale_jitter, size=3)
        ell = float(np.max((mesh.bounds[1] - mesh.bounds[0]) * scale))
        fov = float(rng.uniform(*cfg.fov_deg))
        camera = Camera.from_fov(fov, S, S)
        az, pol = float(rng.uniform(0, 360)), float(rng.uniform(*cfg.polar_deg))
        centre = mesh.center * scale
        eye = centre + ell * float(rng.uniform(*cfg.distance)) * view_direction(az, pol, mesh.up_axis)
        T_cam_from_scaled = look_at(eye, centre, mesh.up)
        roll = rotation_about_axis(np.array([0.0, 0.0, 1.0]),
                                   math.radians(float(rng.uniform(-cfg.roll_deg, cfg.roll_deg))))
        # a small random shift of the look-at point keeps the object off the exact centre
        R = roll @ T_cam_from_scaled.R
        t = roll @ T_cam_from_scaled.t + np.r_[rng.uniform(-0.15, 0.15, 2) * ell, 0.0]
        T_cam_from_cad = Transform9D(R, t, scale)
        light = np.r_[rng.uniform(-0.6, 0.6, 2), 1.0]
        out = renderer.render(camera, [(mesh, T_cam_from_cad)], background=random_background(rng, S, S),
                              near=0.02, far=100.0, light_dir_cam=light / np.linalg.norm(light),
                              ambient=float(rng.uniform(*cfg.ambient)))
        mask = out.instance == 1
        if int(mask.sum()) >= cfg.min_object_pixels:
            break
    rgb = out.rgb.copy()
    depth = out.depth.copy()
    noc = noc_from_points(out.points_cad, mesh)
    noc[~mask] = np.nan
    if rng.uniform() < cfg.occluder_probability:
        ys, xs = np.nonzero(mask)
        for _ in range(int(rng.integers(1, 4))):
            w = int(rng.integers(S // 12, S // 3))
            h = int(rng.integers(S // 12, S // 3))
            cx, cy = int(rng.choice(xs)), int(rng.choice(ys))
            x0, y0 = max(0, cx - w // 2), max(0, cy - h // 2)
            rgb[y0:y0 + h, x0:x0 + w] = hsv_rgb(rng.uniform(), rng.uniform(0, 1), rng.uniform(0.05, 1)).astype(np.uint8)
            noc[y0:y0 + h, x0:x0 + w] = np.nan
            depth[y0:y0 + h, x0:x0 + w] = 0.0  # the occluder's own depth is unknown: a hole
    visible = mask & np.isfinite(noc).all(-1)
    inst = visible.astype(np.int32)
    return types.SimpleNamespace(rgb=rgb, depth=depth, noc=noc, masks=inst, instance_gt=inst, camera=camera,
                                 T_cam_from_cad=T_cam_from_cad, mesh=mesh,
                                 objects=[types.SimpleNamespace(instance_id=1, category=category,
                                                                symmetry=obj.symmetry)])
