"""Correspondences between target and source points (docs/method.md steps 5-7).

- ``select_view``: render selection, the view whose descriptors best cover the target's;
- ``match``: putative correspondences (mutual k-NN by default; mutual NN and NN baselines);
- ``filter_correspondences``: scale mode, consensus graph, bounded maximum clique and gate;
- ``max_clique``: the branch-and-bound maximum clique used by the filter.

Matching knows nothing of models or rendering: it takes descriptors and 3D points as arrays.
"""

from __future__ import annotations

from .clique import CliqueResult, max_clique
from .consistency import FilterInfo, agreement, consensus_graph, filter_correspondences, gate, scale_mode
from .matchers import Matches, match, mutual_knn, mutual_nn, nearest_neighbour
from .view_selection import select_view, view_scores

__all__ = ["CliqueResult", "FilterInfo", "Matches", "agreement", "consensus_graph",
           "filter_correspondences", "gate", "match", "max_clique", "mutual_knn", "mutual_nn",
           "nearest_neighbour", "scale_mode", "select_view", "view_scores"]
