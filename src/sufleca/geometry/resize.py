"""A frame above a pixel budget, at a reduced resolution (docs/conventions.md, section Pixel budget).

The image is area-averaged; depth and masks take the input pixel under each output pixel's centre
(nearest neighbour: a depth is never a blend of two surfaces, and a mask pixel keeps its own
depth); the intrinsics are rescaled with the pixel-centre convention (``Camera.resized``). The
camera frame does not change, so a pose found at the reduced resolution is the pose of the frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from PIL import Image

from ..types import Camera


class ResizedFrame(NamedTuple):
    """One frame at a reduced resolution H' x W': image (H',W',3) uint8, depth (H',W') float32
    metres, masks: one (H',W') bool per input mask, camera: the intrinsics of W' x H'."""

    image: np.ndarray
    depth: np.ndarray
    masks: list[np.ndarray]
    camera: Camera


def size_within_budget(width: int, height: int, max_pixels: int | None) -> tuple[int, int]:
    """The frame size ``(W', H')`` for ``max_pixels``: ``(width, height)`` itself when
    ``width * height <= max_pixels`` or ``max_pixels`` is 0 or None (no limit); else both sides
    scaled by ``sqrt(max_pixels / (width * height))`` and rounded down (at least 1), so that
    ``W' * H' <= max_pixels`` and the aspect ratio is kept to within a pixel."""
    if not max_pixels or width * height <= max_pixels:
        return width, height
    f = math.sqrt(max_pixels / (width * height))
    return max(1, math.floor(width * f)), max(1, math.floor(height * f))


def resize_frame(image: np.ndarray, depth: np.ndarray, masks: Sequence[np.ndarray], *, camera: Camera,
                 width: int, height: int) -> ResizedFrame:
    """The frame ``image`` (H,W,3) uint8, ``depth`` (H,W) metres (0 = invalid), ``masks`` (each
    (H,W) bool) and ``camera`` (W x H) resampled to ``width`` x ``height`` (W' x H', smaller).

    image: area average (PIL's box filter: each output pixel the mean of the input area it covers);
    depth and masks: the input pixel ``(floor((u' + 1/2) W / W'), floor((v' + 1/2) H / H'))`` that
    holds the centre of output pixel ``(u', v')``, the same pixel for both; camera:
    ``camera.resized(W', H')``, i.e. ``fx' = fx W'/W``, ``cx' = (cx + 1/2) W'/W - 1/2`` (and so for
    y). Pure: the inputs are not modified.
    """
    H, W = depth.shape
    cols = np.minimum(((np.arange(width) + 0.5) * (W / width)).astype(np.int64), W - 1)
    rows = np.minimum(((np.arange(height) + 0.5) * (H / height)).astype(np.int64), H - 1)
    small = np.asarray(Image.fromarray(np.ascontiguousarray(image)).resize((width, height), Image.Resampling.BOX))
    return ResizedFrame(small, np.ascontiguousarray(depth[np.ix_(rows, cols)], dtype=np.float32),
                        [np.ascontiguousarray(np.asarray(m, dtype=bool)[np.ix_(rows, cols)]) for m in masks],
                        camera.resized(width, height))
