"""The one entry of verification (docs/method.md step 10): ``verify(mode, fits, ...)``."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from ..config import RenderCompareConfig, VerifyConfig
from ..render.mesh import Mesh
from ..types import Observation, VerificationOutcome
from .crop import crop_view
from .fits import FittedView
from .points import verify_points
from .stage import RenderTarget, target_of, verify_render


def render_target(observation: Observation, X_obs_cam: np.ndarray, cfg: RenderCompareConfig) -> RenderTarget:
    """The ``stage.RenderTarget`` of an instance (its crop view, ``crop.crop_view``, depth tolerance
    and the refinement's observed points) for ``cfg``: what ``verify`` in "render" mode makes on
    every call, made once where several candidate CADs are verified against one observation."""
    view = crop_view(observation.mask, observation.depth, observation.camera, size=cfg.size, margin=cfg.crop_margin)
    return target_of(view, X_obs_cam, cfg)


def verify(mode: str, fits: Sequence[FittedView], *, observation: Observation, X_obs_cam,
           mesh: Mesh, surface_cad, cfg: VerifyConfig, scale_bounds: tuple[float, float, float],
           target: RenderTarget | None = None) -> VerificationOutcome | None:
    """Verify the correspondence fits of the ranked views by ``mode`` and say which pose to keep.

    fits: one ``FittedView`` per ranked view, the selected view first (failed fits included: they
    are recorded). observation: the instance (its mask, depth, camera and ``up_cam``); X_obs_cam:
    (N,3) its lifted points, camera frame; mesh: the CAD (its up axis; rendered in "render" mode);
    surface_cad: (M,3) CAD-frame surface samples (the pool's point maps, "points" mode); cfg: the
    whole ``VerifyConfig`` (``cfg.render`` or ``cfg.points`` is read); scale_bounds: (min scale,
    max scale, max aspect) a refined pose must keep; target: ``render_target(observation,
    X_obs_cam, cfg.render)`` when the caller has it ("render" mode; made here otherwise).

    "render": ``stage.verify_render`` over the successful fits in the crop camera of
    ``cfg.render`` (``crop.crop_view``); None when no fit succeeded. "points":
    ``points.verify_points``; its outcome has ``chosen`` None when no fit succeeded.
    """
    if mode == "render":
        ok = [(f.view, f.T_cam_from_cad) for f in fits if f.ok]
        if not ok:
            return None
        rcfg = cfg.render
        target = target if target is not None else render_target(observation, X_obs_cam, rcfg)
        out = verify_render(mesh, ok, target.view, X_obs_cam=X_obs_cam, cfg=rcfg, scale_bounds=scale_bounds,
                            up_cam=observation.up_cam, target=target)
        return None if out is None else dataclasses.replace(out, fitted=tuple(fits))
    if mode == "points":
        return verify_points(fits, X_obs_cam, surface_cad=surface_cad, depth=observation.depth,
                             camera=observation.camera, up_cad=mesh.up, cfg=cfg.points)
    raise ValueError(f"verification mode {mode!r} is not one of 'render', 'points'")
