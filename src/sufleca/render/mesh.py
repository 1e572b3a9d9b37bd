"""One triangle-mesh type for every CAD source (files, procedural furniture).

Coordinates are in the CAD frame (the file's own frame), metres, with a declared up axis
(``"+y"`` for glTF/ShapeNet/procedural furniture). Colour comes from a texture (``uv`` +
``texture``) or from ``vertex_colors``; when neither is present the mesh renders light grey.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import InputError

UP_AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1),
           "-z": (0, 0, -1)}


@dataclasses.dataclass(frozen=True, eq=False)
class Mesh:
    """vertices (V,3) float32; faces (F,3) int32; uv (V,2) float32 | None, v up (glTF flips on load);
    texture (h,w,3) uint8 | None; vertex_colors (V,3) uint8 | None; up_axis one of ``UP_AXES``."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    up_axis: str = "+y"
    name: str = "mesh"

    def __post_init__(self) -> None:
        V = np.ascontiguousarray(self.vertices, dtype=np.float32)
        F = np.ascontiguousarray(self.faces, dtype=np.int32)
        if V.ndim != 2 or V.shape[1] != 3 or V.shape[0] == 0:
            raise InputError(f"mesh {self.name!r}: expected (V,3) vertices with V > 0, got {V.shape}")
        if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] == 0:
            raise InputError(f"mesh {self.name!r}: expected (F,3) faces with F > 0, got {F.shape}")
        if not np.all(np.isfinite(V)):
            raise InputError(f"mesh {self.name!r}: vertices contain NaN or inf")
        if F.min() < 0 or F.max() >= V.shape[0]:
            raise InputError(f"mesh {self.name!r}: face indices outside [0, {V.shape[0]})")
        if self.up_axis not in UP_AXES:
            raise InputError(f"mesh {self.name!r}: up_axis {self.up_axis!r} not in {sorted(UP_AXES)}")
        object.__setattr__(self, "vertices", V)
        object.__setattr__(self, "faces", F)
        if self.uv is not None:
            uv = np.ascontiguousarray(self.uv, dtype=np.float32)
            if uv.shape != (V.shape[0], 2):
                raise InputError(f"mesh {self.name!r}: uv shape {uv.shape} != ({V.shape[0]}, 2)")
            object.__setattr__(self, "uv", uv)
        if self.texture is not None:
            tex = np.ascontiguousarray(self.texture, dtype=np.uint8)
            if tex.ndim != 3 or tex.shape[2] != 3:
                raise InputError(f"mesh {self.name!r}: texture must be (h,w,3) uint8, got {tex.shape}")
            object.__setattr__(self, "texture", tex)
        if self.vertex_colors is not None:
            vc = np.ascontiguousarray(self.vertex_colors, dtype=np.uint8)
            if vc.shape != (V.shape[0], 3):
                raise InputError(f"mesh {self.name!r}: vertex_colors shape {vc.shape} != ({V.shape[0]}, 3)")
            object.__setattr__(self, "vertex_colors", vc)

    @property
    def bounds(self) -> np.ndarray:
        """(2,3): axis-aligned min and max corner in the CAD frame."""
        return np.stack([self.vertices.min(0), self.vertices.max(0)]).astype(np.float64)

    @property
    def center(self) -> np.ndarray:
        """(3,): centre of the bounding box."""
        b = self.bounds
        return (b[0] + b[1]) / 2

    @property
    def extents(self) -> np.ndarray:
        """(3,): bounding-box side lengths."""
        b = self.bounds
        return b[1] - b[0]

    @property
    def largest_extent(self) -> float:
        return float(self.extents.max())

    @property
    def up(self) -> np.ndarray:
        """(3,) unit up direction in the CAD frame."""
        return np.asarray(UP_AXES[self.up_axis], dtype=np.float64)

    @property
    def has_texture(self) -> bool:
        return self.uv is not None and self.texture is not None
