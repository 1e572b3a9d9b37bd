"""The variants of the synthetic benchmark: named ``AlignerConfig`` overrides and the ablation ladders.

A ``Variant`` is one configuration the benchmark runs (``eval.benchmark``); ``VARIANTS`` holds the
named ones (``sufleca bench synthetic --variant NAME``), ``LADDERS`` the two ablation ladders that
the report prints (``eval.report``): the paper's (docs/method.md, Where this implementation differs
from the paper; README, The ablation ladder) without our verification, and the same steps with it.
This module imports neither the runner nor the report, so both can read it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

from ..config import AlignerConfig
from ..errors import InputError


@dataclasses.dataclass(frozen=True)
class Variant:
    """One configuration of the benchmark: ``AlignerConfig`` overrides and the features used.

    features: ``"model"`` (the model under test) or ``"untrained"`` (random weights, same
    architecture).
    """

    name: str
    config: Mapping[str, Any]
    features: str = "model"
    description: str = ""

    def aligner_config(self) -> AlignerConfig:
        return AlignerConfig.from_dict(dict(self.config))


_FILTER_OFF = {"enabled": False}
_VERIFY_OFF = {"enabled": False}
VARIANTS: dict[str, Variant] = {
    # the paper's ablation ladder (README, The ablation ladder), all without our geometric verification
    "nn": Variant("nn", {"matcher": {"method": "nn"}, "filter": _FILTER_OFF, "verify": _VERIFY_OFF},
                  description="NN, no filter, no verification"),
    "mutual_nn": Variant("mutual_nn", {"matcher": {"method": "mutual_nn"}, "filter": _FILTER_OFF,
                                       "verify": _VERIFY_OFF}, description="mutual NN, no filter, no verification"),
    "mutual_knn": Variant("mutual_knn", {"matcher": {"method": "mutual_knn"}, "filter": _FILTER_OFF,
                                         "verify": _VERIFY_OFF},
                          description="mutual k-NN, no filter, no verification"),
    "paper": Variant("paper", {"verify": _VERIFY_OFF},
                     description="the paper's method as written: mutual k-NN + filter, no verification"),
    # the same ladder with our verification (the default)
    "nn_verify": Variant("nn_verify", {"matcher": {"method": "nn"}, "filter": _FILTER_OFF},
                         description="NN, no filter + verification"),
    "mutual_nn_verify": Variant("mutual_nn_verify", {"matcher": {"method": "mutual_nn"}, "filter": _FILTER_OFF},
                                description="mutual NN, no filter + verification"),
    "mutual_knn_verify": Variant("mutual_knn_verify", {"matcher": {"method": "mutual_knn"}, "filter": _FILTER_OFF},
                                 description="mutual k-NN, no filter + verification"),
    "full": Variant("full", {}, description="mutual k-NN + filter + render-and-compare verification (the default)"),
    "points": Variant("points", {"verify": {"mode": "points"}},
                      description="mutual k-NN + filter + point-agreement verification (3 views)"),
    "untrained": Variant("untrained", {}, features="untrained", description="full method, untrained encoder"),
    "turns": Variant("turns", {"verify": {"mode": "points", "points": {"turns": 2, "free_space_weight": 1.0,
                                                                       "refine_iters": 10}}},
                     description="points + half turns, free space, translation ICP"),
}
# The ablation ladders the report prints: each step adds one stage; the two differ only in verification.
LADDERS: dict[str, tuple[str, ...]] = {
    "paper (no verification)": ("nn", "mutual_nn", "mutual_knn", "paper"),
    "with verification": ("nn_verify", "mutual_nn_verify", "mutual_knn_verify", "full"),
}


def resolve_variants(names: Sequence[str | Variant] | None) -> list[Variant]:
    """Variants by name (all of :data:`VARIANTS` when ``None`` or empty) or given as ``Variant``s
    (a settings sweep); unknown names fail; a repeated name counts once."""
    if not names:
        return list(VARIANTS.values())
    given = {v.name: v for v in names if isinstance(v, Variant)}  # ad-hoc variants (settings sweeps)
    unknown = [n for n in names if not isinstance(n, Variant) and n not in VARIANTS]
    if unknown:
        raise InputError(f"variant(s) {', '.join(map(repr, unknown))} unknown; choose from {', '.join(VARIANTS)}")
    chosen = [v if isinstance(v, Variant) else VARIANTS[v] for v in names]
    return list({v.name: given.get(v.name, v) for v in chosen}.values())
