"""Template views of a CAD for retrieval, and the object-centred crops both templates and queries use.

Every CAD of a retrieval library is rendered from ``sum(views_per_ring)`` (default 32 + 16 = 48)
viewpoints (48 templates per CAD, as in the paper; docs/method.md, Zero-shot retrieval). Each ring is a Fibonacci spiral of
view directions over the spherical cap between ``polar_min_deg`` and ``polar_max_deg`` from the
CAD's up axis (uniform in the cosine of the polar angle, so evenly spread over the cap; the default
cap, 20°–100°, is biased to views from above the horizon, as indoor cameras see furniture); each
ring has its own camera distance, as a multiple of the distance at which the CAD's bounding sphere
just fills the vertical field of view. The default rings are a whole-object ring (factor 1.0) and a
zoomed-in ring (factor 0.6: the camera is close, the object overflows the frame, like a close or
truncated observation). The rings' spirals are rotated against each other in azimuth so the 48
directions are all distinct.

Templates compare shape, not appearance: a uniform grey albedo shaded by a headlight over a plain
grey background. Templates and queries go through the same ``object_crop``: the square box around
the object mask grown by ``crop_margin`` (``models.base.square_crop_box``), everything outside the
mask painted ``background``, resized to the featuriser's input size.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
import torch.nn.functional as F

from ..config import ConfigBase
from ..errors import ConfigError, InputError
from ..models.base import crop_padded, square_crop_box
from ..render.mesh import Mesh
from ..render.views import look_at, up_frame
from ..types import Camera, Transform9D

GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))  # radians


@dataclasses.dataclass(frozen=True)
class TemplateConfig(ConfigBase):
    """How template views are placed, rendered and cropped (part of an index's cache key)."""

    views_per_ring: tuple[int, ...] = (32, 16)  # Fibonacci-spiral directions per ring
    distance_factors: tuple[float, ...] = (1.0, 0.6)  # per ring: camera distance / bounding-sphere fit distance
    polar_min_deg: float = 20.0  # cap of view directions, polar angle from the up axis
    polar_max_deg: float = 100.0
    fov_deg: float = 45.0  # vertical = horizontal field of view of the square render
    render_scale: float = 1.25  # render side = round(render_scale * input_size)
    crop_margin: float = 0.10  # object crop grown by this fraction of its side on each side
    background: tuple[int, int, int] = (128, 128, 128)  # templates' and masked queries' background
    shade_grey: float = 0.85  # uniform albedo of the templates (grey level in [0, 1])
    ambient: float = 0.45  # ambient fraction of the headlight shading

    def __post_init__(self) -> None:
        n = type(self).__name__
        if len(self.views_per_ring) == 0 or len(self.views_per_ring) != len(self.distance_factors):
            raise ConfigError(f"{n}.views_per_ring={self.views_per_ring!r}: needs one entry per "
                              f"distance_factors entry ({self.distance_factors!r}), at least one")
        if any(int(v) != v or v < 1 for v in self.views_per_ring):
            raise ConfigError(f"{n}.views_per_ring={self.views_per_ring!r}: entries must be integers >= 1")
        half = math.radians(self.fov_deg) / 2 if 0 < self.fov_deg < 180 else None
        if half is None:
            raise ConfigError(f"{n}.fov_deg={self.fov_deg!r}: must be in (0, 180)")
        # the camera must stay outside the bounding sphere: factor * rho / sin(half) > rho
        lo = math.sin(half)
        if any(not (lo * 1.05 < f) or not math.isfinite(f) for f in self.distance_factors):
            raise ConfigError(f"{n}.distance_factors={self.distance_factors!r}: each must exceed "
                              f"1.05 sin(fov/2) = {1.05 * lo:.3f} (camera outside the bounding sphere)")
        if not 0 <= self.polar_min_deg < self.polar_max_deg <= 180:
            raise ConfigError(f"{n}.polar_min_deg={self.polar_min_deg!r}: need 0 <= polar_min_deg < "
                              f"polar_max_deg <= 180 (polar_max_deg={self.polar_max_deg!r})")
        if not 0.25 <= self.render_scale <= 8:
            raise ConfigError(f"{n}.render_scale={self.render_scale!r}: must be in [0.25, 8]")
        if not 0 <= self.crop_margin <= 1:
            raise ConfigError(f"{n}.crop_margin={self.crop_margin!r}: must be in [0, 1]")
        bg = tuple(self.background)
        if len(bg) != 3 or any(int(c) != c or not 0 <= c <= 255 for c in bg):
            raise ConfigError(f"{n}.background={self.background!r}: expected (r, g, b) integers in 0..255")
        object.__setattr__(self, "background", tuple(int(c) for c in bg))
        object.__setattr__(self, "views_per_ring", tuple(int(v) for v in self.views_per_ring))
        object.__setattr__(self, "distance_factors", tuple(float(f) for f in self.distance_factors))
        if not 0 <= self.shade_grey <= 1:
            raise ConfigError(f"{n}.shade_grey={self.shade_grey!r}: must be in [0, 1]")
        if not 0 <= self.ambient <= 1:
            raise ConfigError(f"{n}.ambient={self.ambient!r}: must be in [0, 1]")

    @property
    def n_views(self) -> int:
        return int(sum(self.views_per_ring))


def template_directions(config: TemplateConfig) -> tuple[np.ndarray, np.ndarray]:
    """Unit view directions in the up frame (third axis up) and the ring of each.

    Returns ``(d (V,3) float64, ring (V,) int64)``, ``d = (sin φ cos θ, sin φ sin θ, cos φ)`` pointing
    from the object centre towards the camera; ring ``r`` holds ``views_per_ring[r]`` Fibonacci-spiral
    directions with ``cos φ`` uniform over the cap, its azimuths turned by ``r`` golden angles / 2.
    """
    c0 = math.cos(math.radians(config.polar_min_deg))
    c1 = math.cos(math.radians(config.polar_max_deg))
    dirs, rings = [], []
    for r, n in enumerate(config.views_per_ring):
        i = np.arange(n, dtype=np.float64)
        cos_phi = c0 - (i + 0.5) / n * (c0 - c1)
        sin_phi = np.sqrt(np.clip(1 - cos_phi ** 2, 0, None))
        theta = i * GOLDEN_ANGLE + r * GOLDEN_ANGLE / 2
        dirs.append(np.stack([sin_phi * np.cos(theta), sin_phi * np.sin(theta), cos_phi], axis=1))
        rings.append(np.full(n, r, dtype=np.int64))
    return np.concatenate(dirs), np.concatenate(rings)


def template_poses(mesh: Mesh, config: TemplateConfig, render_size: int) -> tuple[Camera, list[Transform9D], float, float]:
    """The square template camera and one ``T_cam_from_cad`` per template view of ``mesh``.

    The camera looks at the bounding-box centre ``c`` from ``c + dist_r * d`` (``d`` from
    ``template_directions`` mapped to the CAD frame by ``render.views.up_frame``, whose third axis is
    the mesh's up axis and whose first is the CAD front (+z for +y up)), with the CAD's up
    axis up in the image; ``dist_r = distance_factors[r] * rho / sin(fov/2)``, ``rho`` the radius of
    the bounding box's circumsphere. Returns ``(camera, poses, near, far)`` (clip distances that
    enclose the whole bounding sphere from every view).
    """
    camera = Camera.from_fov(config.fov_deg, render_size, render_size)
    rho = float(np.linalg.norm(mesh.extents)) / 2
    if not rho > 0:
        raise InputError(f"mesh {mesh.name!r}: zero extent, cannot place template cameras")
    c = mesh.center
    d_up, ring = template_directions(config)
    d_cad = d_up @ up_frame(mesh.up_axis).T  # rows: d_up[0] e1 + d_up[1] e2 + d_up[2] e3
    fit = rho / math.sin(math.radians(config.fov_deg) / 2)
    dist = np.asarray(config.distance_factors)[ring] * fit
    poses = [look_at(c + dk * dd, c, mesh.up) for dk, dd in zip(dist, d_cad)]
    near = max(float(dist.min() - rho) * 0.5, 1e-4 * rho)
    far = float(dist.max() + rho) * 1.5
    return camera, poses, near, far


def _resize_rgb(rgb: np.ndarray, size: int) -> np.ndarray:
    """(h,w,3) uint8 -> (size,size,3) uint8, bilinear with antialiasing."""
    if rgb.shape[:2] == (size, size):
        return rgb
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float()
    y = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    return y[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()


def object_crop(image: np.ndarray, mask: np.ndarray, size: int, *, margin: float,
                background: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The object-centred square crop used for templates and queries alike.

    image: (H,W,3) uint8; mask: (H,W) bool, non-empty. The square ``square_crop_box(mask, margin)``
    is cut out (zero padding outside the image), every pixel outside the mask is set to
    ``background``, and the crop is resized to ``size`` x ``size``.
    Returns ``(crop (size,size,3) uint8, crop_mask (side,side) bool)``; the mask stays at the crop's
    native resolution ``side`` so that patch coverage is computed exactly (``pooling.patch_coverage``).
    """
    img = np.asarray(image)
    m = np.asarray(mask, dtype=bool)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise InputError(f"image: expected (H,W,3) uint8, got shape {img.shape} dtype {img.dtype}")
    if m.shape != img.shape[:2]:
        raise InputError(f"mask: shape {m.shape} does not match the image's {img.shape[:2]}")
    if not m.any():
        raise InputError("mask: empty (no object pixel)")
    x0, y0, side = square_crop_box(m, margin)
    crop = crop_padded(img, x0, y0, side)
    crop_mask = crop_padded(m, x0, y0, side)
    crop[~crop_mask] = np.asarray(background, dtype=np.uint8)
    return _resize_rgb(crop, int(size)), crop_mask


@dataclasses.dataclass(frozen=True)
class TemplateSet:
    """The template crops of one CAD.

    crops: (V',size,size,3) uint8 featuriser inputs; masks: V' crop masks, (side_i,side_i) bool
    each, at the crops' native resolution; views: (V',) int64 indices into ``template_directions`` of the views whose render
    was not empty (a view whose render shows no pixel of the object is left out).
    """

    crops: np.ndarray
    masks: list[np.ndarray]
    views: np.ndarray


def render_templates(mesh: Mesh, renderer, config: TemplateConfig, size: int) -> TemplateSet:
    """Render, mask and crop the template views of ``mesh`` for a featuriser of input ``size``.

    renderer: a ``render.renderer.Renderer`` of side ``round(config.render_scale * size)``.
    """
    side = round(config.render_scale * size)
    if (renderer.width, renderer.height) != (side, side):
        raise InputError(f"renderer: expected {side}x{side} for templates of size {size}, "
                         f"got {renderer.width}x{renderer.height}")
    camera, poses, near, far = template_poses(mesh, config, side)
    crops, masks, views = [], [], []
    for v, T in enumerate(poses):
        out = renderer.render(camera, [(mesh, T)], background=config.background, near=near, far=far,
                              flat_color=config.shade_grey, ambient=config.ambient)
        m = out.instance > 0
        if not m.any():
            continue
        crop, crop_mask = object_crop(out.rgb, m, size, margin=config.crop_margin, background=config.background)
        crops.append(crop)
        masks.append(crop_mask)
        views.append(v)
    arr = np.stack(crops) if crops else np.zeros((0, size, size, 3), np.uint8)
    return TemplateSet(crops=arr, masks=masks, views=np.asarray(views, dtype=np.int64))
