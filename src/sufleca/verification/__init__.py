"""Verification of pose hypotheses (docs/method.md step 10, our addition to the paper's method).

The correspondence fits of the best few pool views (``FittedView``), each turned about the CAD's
own up axis, are compared with the observation and the best pose is kept; ``verify(mode, ...)``
(``entry``) is the one entry. ``mode = "render"``: each pose is rendered in the observation's own
camera over the crop around the instance mask (``crop``) and scored against the observed mask and
depth (``scoring``); the best few are refined locally in 9D (``refine``); the best-scoring pose is
kept with a ``confident`` flag (``stage.verify_render``, ``RenderOutcome``). ``mode = "points"``:
point agreement of the posed CAD surface with the lifted points (``points.verify_points``,
``PointsOutcome``). This package imports the renderer and ``geometry``; the pipeline calls it,
never the other way round.
"""

from .crop import CropView, crop_view
from .entry import render_target, verify
from .fits import FittedView
from .points import PointHypothesis, PointsOutcome, verify_points
from .refine import refine_pose
from .scoring import FAILED_SCORE, RenderScore, compare, render_pose, score_pose
from .stage import Hypothesis, RenderOutcome, RenderTarget, verify_render

__all__ = ["FAILED_SCORE", "CropView", "FittedView", "Hypothesis", "PointHypothesis", "PointsOutcome",
           "RenderOutcome", "RenderScore", "RenderTarget", "compare", "crop_view", "refine_pose", "render_pose",
           "render_target", "score_pose", "verify", "verify_points", "verify_render"]
