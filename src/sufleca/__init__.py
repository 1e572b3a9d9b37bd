"""sufleca: align a CAD model to an object seen in one RGB image (9D pose + fit score).

Public API: ``Camera``, ``Transform9D``, ``Observation``, ``AlignmentResult`` (from ``types``),
``AlignerConfig`` (from ``config``); the ``Aligner`` and ``load_model`` live in ``pipeline`` and
``models`` and are imported lazily so that ``import sufleca`` stays light.
"""

from __future__ import annotations

from typing import Any

from .config import AlignerConfig
from .errors import InputError, SuflecaError
from .types import AlignmentResult, Camera, Observation, Transform9D

__version__ = "0.1.0"
__all__ = ["Aligner", "AlignerConfig", "AlignmentResult", "Camera", "InputError", "Observation",
           "SuflecaError", "Transform9D", "load_model"]


def __getattr__(name: str) -> Any:
    if name == "Aligner":
        from .pipeline import Aligner
        return Aligner
    if name == "load_model":
        from .models.feature_model import load_model
        return load_model
    raise AttributeError(f"module 'sufleca' has no attribute {name!r}")
