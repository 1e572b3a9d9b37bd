"""The rotation of an object seen in several frames: a weighted vote under its symmetry, then a mean.

A member's rotation ``R`` (world from CAD) is equivalent to ``R @ S_j`` for every rotation ``S_j``
of the CAD's symmetry about its up axis (``k`` of them: 1, 2, 4, or 36 standing in for a full turn).
The distance of two rotations is the smallest geodesic angle over those equivalents. Each member's
rotation is a hypothesis; its support is the summed weight of the members within ``vote_deg`` of it;
the best hypothesis wins (ties: the earlier, i.e. the heavier member), and its agreeing members are
averaged (the weighted chordal mean, projected back onto the rotations by SVD), each taken in its
equivalent nearest the winner, re-expressed in the equivalent that most of the agreeing weight was
fitted in (so that a CAD nearly but not exactly symmetric keeps the orientation its majority chose). A turned member therefore never pulls the mean: it does not agree.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from ..geometry.transforms import rotation_about_axis


def symmetry_rotations(k: int, up: Sequence[float]) -> np.ndarray:
    """(k,3,3) rotations by ``2 pi j / k`` (j = 0..k-1) about ``up`` (3,), CAD frame."""
    if k < 1:
        raise ValueError(f"symmetry order must be >= 1, got {k}")
    return np.stack([rotation_about_axis(np.asarray(up, float), 2 * np.pi * j / k) for j in range(k)])


def angles_deg(R_a: np.ndarray, R_b: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(angle, j)``: for rotations R_a (n,3,3) and R_b (m,3,3) the (n,m) smallest geodesic angle in
    degrees between ``R_a[i]`` and ``R_b[l] @ S[j]`` over the symmetry rotations S (k,3,3), and the
    (n,m) index j that attains it."""
    Rb_sym = np.einsum("mab,kbc->mkac", R_b, S)  # (m,k,3,3)
    tr = np.einsum("nba,mkba->nmk", R_a, Rb_sym)  # trace(R_a^T R_b S_j)
    ang = np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))
    j = np.argmin(ang, axis=2)
    return np.take_along_axis(ang, j[..., None], axis=2)[..., 0], j


def project_to_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation (3,3) nearest to ``M`` (3,3) in the Frobenius norm (SVD, det +1)."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


@dataclasses.dataclass(frozen=True)
class Vote:
    """The outcome of ``vote_rotation``: the averaged rotation (3,3), the agreeing members (indices,
    input order), the symmetry index j (n,) that puts each member nearest the winner, and the share
    of the total weight that agrees."""

    R: np.ndarray
    agree: np.ndarray
    sym_index: np.ndarray
    support: float


def vote_rotation(R: np.ndarray, weights: np.ndarray, *, symmetry_order: int = 1, up: Sequence[float] = (0, 1, 0),
                  vote_deg: float = 20.0) -> Vote:
    """Vote among the member rotations R (n,3,3) with weights (n,) > 0 (module docstring)."""
    R = np.asarray(R, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    S = symmetry_rotations(int(symmetry_order), up)
    ang, j = angles_deg(R, R, S)  # ang[h, i]: member i against hypothesis h
    support = (ang <= vote_deg) @ w
    h = int(np.argmax(support))
    agree = np.flatnonzero(ang[h] <= vote_deg)
    # of the k equivalents, the one most agreeing members were fitted in: a CAD nearly but not quite
    # symmetric keeps the orientation its majority chose (the pooled support cannot tell)
    k = len(S)
    shift = int(np.argmax(np.bincount(j[h, agree], weights=w[agree], minlength=k)))
    sym_index = (j[h] - shift) % k
    Ri = np.einsum("nab,nbc->nac", R[agree], S[sym_index[agree]])
    mean = project_to_rotation(np.einsum("n,nab->ab", w[agree], Ri))
    return Vote(mean, agree, sym_index, float(support[h] / w.sum()))
