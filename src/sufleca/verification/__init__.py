"""Render-and-compare verification of pose hypotheses (our addition to the paper's method).

The correspondence fits of the best few pool views, each turned about the CAD's own up axis, are
rendered in the observation's own camera over the crop around the instance mask and scored against
the observed mask and depth (``scoring``); the best few are refined locally in 9D (``refine``); the
best-scoring pose is kept with a ``confident`` flag (``stage.verify_render``). This package imports
the renderer and ``geometry``; the pipeline calls it, never the other way round.
"""

from .crop import CropView, crop_view
from .refine import refine_pose
from .scoring import FAILED_SCORE, RenderScore, compare, render_pose, score_pose
from .stage import Hypothesis, VerificationOutcome, verify_render

__all__ = ["FAILED_SCORE", "CropView", "Hypothesis", "RenderScore", "VerificationOutcome", "compare", "crop_view",
           "refine_pose", "render_pose", "score_pose", "verify_render"]
