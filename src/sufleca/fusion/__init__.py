"""Multi-view fusion: one pose per object from every frame that sees it (docs/fusion.md).

``read_members`` reads a ``sufleca predict`` CSV; ``fuse_scene`` associates one scene's detections
into objects, votes each object's rotation under its symmetry and places it jointly with one
depth-scale factor per frame; ``fuse_predictions`` does it for a whole dataset into an objects CSV.
Imports geometry and the ground floor only, never the pipeline.
"""

from .config import FusionConfig
from .fuse import FusedObject, fuse_group, fuse_scene
from .members import Member, read_members
from .run import fuse_predictions

__all__ = ["FusedObject", "FusionConfig", "Member", "fuse_group", "fuse_predictions", "fuse_scene", "read_members"]
