"""Render a posed CAD in the observation's crop camera and score it against the observed mask and depth.

With ``M`` the observed mask pixels of the crop, ``M_v ⊆ M`` those with valid depth, ``R`` the pixels
the posed CAD covers (z-buffered render), ``D_r`` its depth, ``D_o`` the observed depth and ``τ`` the
depth tolerance (metres):

- depth agreement  ``A = Σ_{p ∈ M_v ∩ R} (1 − min(|D_r − D_o|, τ) / τ) / |M_v|`` (a mask pixel the
  render misses counts 0);
- free space ``F = {p ∈ R \\ M : D_o(p) > 0 and D_o(p) > D_r(p) + τ}``: rendered pixels outside the
  mask where the camera sees *past* the CAD (the CAD would be solid in observed empty space);
  rendered pixels outside the mask where the observed surface is *nearer* (an occluder) or about
  as near (a touching surface, a mask edge), or has no depth, do not count against the pose;
- silhouette agreement ``S = |M ∩ R| / (|M| + |F|)``, coverage ``C = |M ∩ R| / |M|``, free-space
  share ``V = |F| / |R|``;
- score ``w_d A + w_s S − w_f V`` (``RenderCompareConfig`` weights). A pose that renders nothing
  in the crop, or a crop with no valid depth in the mask, gets ``FAILED_SCORE``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import numpy as np

from ..render.mesh import Mesh
from ..render.renderer import Renderer, RenderOutput
from ..types import Transform9D
from .crop import CropView

FAILED_SCORE = -math.inf


@dataclasses.dataclass(frozen=True)
class RenderScore:
    """The terms of one render-and-compare score (module docstring); ``score`` is their weighted sum."""

    score: float
    depth_agreement: float = 0.0
    silhouette: float = 0.0
    coverage: float = 0.0
    free_space: float = 0.0
    n_rendered: int = 0

    @property
    def failed(self) -> bool:
        return not math.isfinite(self.score)

    def to_dict(self) -> dict[str, Any]:
        return {"score": None if self.failed else round(self.score, 6),
                "depth_agreement": round(self.depth_agreement, 6), "silhouette": round(self.silhouette, 6),
                "coverage": round(self.coverage, 6), "free_space": round(self.free_space, 6),
                "n_rendered": int(self.n_rendered)}


def free_space_pixels(rendered_depth: np.ndarray, view: CropView, tau: float) -> np.ndarray:
    """(size, size) bool: rendered pixels outside the mask where the observed depth is valid and more
    than ``tau`` farther than the render (``F`` of the module docstring)."""
    Dr = np.asarray(rendered_depth)
    return (Dr > 0) & ~view.mask & (view.depth > 0) & (view.depth > Dr + tau)


def compare(rendered_depth: np.ndarray, view: CropView, tau: float, weights: tuple[float, float, float]
            ) -> RenderScore:
    """Score a rendered depth map (size, size; 0 = background) against ``view`` (module docstring).

    weights: (w_d, w_s, w_f). tau: depth tolerance in metres (> 0).
    """
    Dr = np.asarray(rendered_depth, dtype=np.float64)
    R = Dr > 0
    n_r = int(R.sum())
    M = view.mask
    Do = view.depth.astype(np.float64)
    Mv = M & (Do > 0)
    if n_r == 0 or not Mv.any():
        return RenderScore(FAILED_SCORE, n_rendered=n_r)
    both = Mv & R
    agree = np.zeros_like(Dr)
    agree[both] = 1.0 - np.minimum(np.abs(Dr[both] - Do[both]), tau) / tau
    A = float(agree.sum() / Mv.sum())
    free = free_space_pixels(Dr, view, tau)
    n_free = int(free.sum())
    n_hit = int((M & R).sum())
    S = n_hit / (int(M.sum()) + n_free)
    C = n_hit / int(M.sum())
    V = n_free / n_r
    w_d, w_s, w_f = weights
    return RenderScore(w_d * A + w_s * S - w_f * V, A, S, C, V, n_r)


@functools.lru_cache(maxsize=4)
def crop_renderer(size: int) -> Renderer:
    """The process's renderer of ``size`` x ``size`` crops (one per size; the GL context is shared,
    meshes stay cached on the GPU between calls)."""
    return Renderer(size, size)


def render_pose(mesh: Mesh, T_cam_from_cad: Transform9D, view: CropView,
                renderer: Renderer | None = None) -> RenderOutput | None:
    """Render ``mesh`` posed by ``T_cam_from_cad`` in ``view.camera`` (z-buffered), or None when its
    box lies wholly behind the camera. Near/far planes are set from the posed box."""
    lo, hi = mesh.bounds
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    z = T_cam_from_cad.apply(corners)[:, 2]
    if not np.all(np.isfinite(z)) or z.max() <= 1e-3:
        return None
    near = max(1e-3, 0.5 * float(z.min())) if z.min() > 0 else 1e-3
    far = 2.0 * float(z.max()) + 0.01
    ren = renderer or crop_renderer(view.camera.width)
    return ren.render(view.camera, [(mesh, T_cam_from_cad)], near=near, far=far)


def score_pose(mesh: Mesh, T_cam_from_cad: Transform9D, view: CropView, *, tau: float,
               weights: tuple[float, float, float], renderer: Renderer | None = None
               ) -> tuple[RenderScore, RenderOutput | None]:
    """Render and score one pose; a pose that renders nothing gets ``FAILED_SCORE`` (never raises)."""
    out = render_pose(mesh, T_cam_from_cad, view, renderer)
    if out is None:
        return RenderScore(FAILED_SCORE), None
    return compare(out.depth, view, tau, weights), out
