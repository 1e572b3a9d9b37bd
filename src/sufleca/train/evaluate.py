"""Validation: the symmetry-aware NOC error of a model on pipeline crops."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import InputError
from ..models.feature_model import FeatureModel
from ..models.noc_head import noc_expectation, symmetric_noc_error
from .crops import NORMAL_QUANT, CropSet


@torch.no_grad()
def evaluate_noc(model: FeatureModel, crops: CropSet, *, batch_size: int = 32,
                 device: torch.device | str = "cpu", per_object: bool = False) -> dict[str, Any]:
    """Symmetry-aware NOC error (Euclidean, NOC units) on the target object of each crop.

    ``crops`` must be built with ``context = 1`` (the pipeline's crops) at the model's input size;
    predictions are bilinearly upsampled logits' expectations at the crop resolution. Returns
    mean and median over all evaluated pixels, mean of per-object means, and counts. With
    ``per_object``, ``objects`` lists per crop ``source``, ``error`` (its mean symmetric error) and
    ``quarter_turn_error`` (the same error with any quarter turn about up allowed: far below
    ``error`` when the prediction is the object turned by a quarter or half turn).
    """
    if crops.context != 1:
        raise InputError(f"evaluate_noc: crops need context 1 (pipeline crops), got {crops.context}")
    if model.noc_head is None:
        raise InputError("evaluate_noc: the model has no NOC head")
    if (crops.normals is not None) != (model.inputs == "rgbn"):
        raise InputError(f"evaluate_noc: the model's inputs are {model.inputs!r} but the crops "
                         f"{'have' if crops.normals is not None else 'lack'} normals")
    was = model.training
    model.eval()
    errs, per_obj = [], []
    objects: list[dict[str, Any]] = []
    for s in range(0, len(crops), batch_size):
        sl = slice(s, s + batch_size)
        x = crops.rgb[sl].to(device).float() / 255
        if crops.normals is not None:
            x = torch.cat([x, crops.normals[sl].to(device).float() / NORMAL_QUANT], dim=1)
        logits = model(x)["noc_logits"]
        logits = F.interpolate(logits, size=x.shape[-2:], mode="bilinear", align_corners=False)
        pred = noc_expectation(logits, model.config.n_bins).cpu()  # (b,3,S,S)
        for j in range(pred.shape[0]):
            i = s + j
            sel = (crops.inst[i] == int(crops.target[i])) & torch.isfinite(crops.noc[i].float()).all(0)
            if not bool(sel.any()):
                continue
            k = int(crops.sym[i, int(crops.target[i])])
            e = symmetric_noc_error(pred[j][:, sel].T, crops.noc[i].float()[:, sel].T, k)
            errs.append(e)
            per_obj.append(float(e.mean()))
            if per_object:
                e4 = symmetric_noc_error(pred[j][:, sel].T, crops.noc[i].float()[:, sel].T, 4)
                objects.append({"source": list(crops.sources[i]), "error": float(e.mean()),
                                "quarter_turn_error": min(float(e4.mean()), float(e.mean()))})
    model.train(was)
    if not errs:
        return {"mean": float("nan"), "median": float("nan"), "object_mean": float("nan"),
                "n_objects": 0, "n_pixels": 0}
    allv = torch.cat(errs)
    out: dict[str, Any] = {"mean": float(allv.mean()), "median": float(allv.median()),
                           "object_mean": float(np.mean(per_obj)), "object_median": float(np.median(per_obj)),
                           "n_objects": len(per_obj), "n_pixels": int(allv.numel())}
    if per_object:
        out["objects"] = objects
    return out
