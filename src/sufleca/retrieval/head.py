"""A retrieval head: a small per-patch network over a feature model's descriptors, trained to tell CADs apart.

The feature model's descriptors are trained for NOC regression (docs/method.md, Feature model): they say where on an
object a patch lies, much less which of several similar CADs of a category it belongs to. The head
maps each unit descriptor ``x`` (dim ``in_dim``) to ``normalize(W_skip x + MLP(x))`` (dim
``out_dim``), applied independently at every patch, and is trained contrastively
(``retrieval.head_train``): the masked mean of a query's head descriptors must be nearer to one of
its CAD's template views than to any view of the other CADs of the batch. Patches stay patches, so
the index's pooled coarse search and the dense rerank use the head's descriptors unchanged.

A head belongs to the feature model it was trained on: its file records that model's
``weights_hash`` and ``load_head`` refuses any other. ``HeadFeaturizer`` (feature model + head) is
a ``DenseFeaturizer`` whose ``weights_hash`` covers both, so an index built with it refuses a query
featurised without it (``StaleCacheError``).

File: ``torch.save`` of ``{"format": "sufleca-retrieval-head", "version": 1, "config": ...,
"state_dict": ..., "base_weights_hash": ..., "meta": {...}}``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..config import ConfigBase
from ..errors import ConfigError, InputError, StaleCacheError
from ..io import load_torch_file, save_torch_atomic
from ..models.base import DenseFeaturizer
from .pooling import patch_positions

FORMAT = "sufleca-retrieval-head"
FORMAT_VERSION = 1
DEFAULT_HEAD_FILE = "retrieval_head.pt"


@dataclasses.dataclass(frozen=True)
class RetrievalHeadConfig(ConfigBase):
    """Shape of the per-patch head: ``in_dim`` (the feature model's dim) -> ``hidden`` x ``layers``
    -> ``out_dim``, with a linear skip connection from input to output."""

    in_dim: int = 64
    hidden: int = 256
    layers: int = 2
    out_dim: int = 64
    position_freqs: int = 0  # > 0: the MLP also sees the patch's crop position (Fourier features)

    def __post_init__(self) -> None:
        for name in ("in_dim", "hidden", "layers", "out_dim"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ConfigError(f"{type(self).__name__}.{name}={v!r}: must be an integer >= 1")
        if not isinstance(self.position_freqs, (int, np.integer)) or not 0 <= self.position_freqs <= 8:
            raise ConfigError(f"{type(self).__name__}.position_freqs={self.position_freqs!r}: must be an "
                              f"integer in 0..8")

    @property
    def position_dim(self) -> int:
        return 2 + 4 * self.position_freqs if self.position_freqs else 0


def position_features(pos: torch.Tensor, freqs: int) -> torch.Tensor:
    """(..., 2) positions in [-0.5, 0.5] -> (..., 2 + 4 freqs): the positions, then sin and cos of
    ``2^k pi`` times each coordinate, k = 0 .. freqs-1."""
    feats = [pos]
    for k in range(freqs):
        a = pos * (math.pi * 2.0 ** k)
        feats += [torch.sin(a), torch.cos(a)]
    return torch.cat(feats, dim=-1)


class RetrievalHead(nn.Module):
    """Per-patch MLP with a linear skip: (..., in_dim) -> (..., out_dim), unit norm over the last axis."""

    def __init__(self, config: RetrievalHeadConfig | None = None) -> None:
        super().__init__()
        cfg = config or RetrievalHeadConfig()
        self.config = cfg
        layers: list[nn.Module] = []
        d = cfg.in_dim + cfg.position_dim
        for _ in range(cfg.layers):
            layers += [nn.Linear(d, cfg.hidden), nn.LayerNorm(cfg.hidden), nn.GELU()]
            d = cfg.hidden
        layers.append(nn.Linear(d, cfg.out_dim))
        self.mlp = nn.Sequential(*layers)
        self.skip = nn.Linear(cfg.in_dim, cfg.out_dim, bias=False)

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        """x: (..., in_dim) descriptors; pos: (..., 2) crop positions (``patch_positions``), needed
        when ``position_freqs`` > 0. Returns (..., out_dim) unit rows."""
        h = x
        if self.config.position_freqs:
            if pos is None:
                raise InputError("retrieval head: this head needs the patch positions")
            h = torch.cat([x, position_features(pos.to(x.dtype), self.config.position_freqs)], dim=-1)
        return F.normalize(self.skip(x) + self.mlp(h), dim=-1)

    def digest(self) -> str:
        """Hash of the config and the parameters (16 hex digits)."""
        h = hashlib.sha256(repr(sorted(self.config.to_dict().items())).encode())
        for name, t in sorted(self.state_dict().items()):
            h.update(name.encode())
            h.update(t.detach().cpu().contiguous().numpy().tobytes())
        return h.hexdigest()[:16]


class HeadFeaturizer(DenseFeaturizer):
    """``base`` (a ``DenseFeaturizer``) followed by a ``RetrievalHead`` at every patch.

    feature_maps: (B,H,W,3) uint8 -> (B, out_dim, h, w) float32, unit norm over the channel axis.
    """

    def __init__(self, base: DenseFeaturizer, head: RetrievalHead) -> None:
        if head.config.in_dim != base.dim:
            raise InputError(f"retrieval head: expects {head.config.in_dim}-dim descriptors, the feature "
                             f"model gives {base.dim}")
        self.base = base
        self.head = head.to(base.device).eval()
        self.dim = head.config.out_dim
        self.input_size = base.input_size
        self.device = base.device
        self.inputs = base.inputs
        self.head_hash = head.digest()
        self.head_path: str | None = None  # the file it was loaded from (recorded in indices)
        self.weights_hash = hashlib.sha256(f"{base.weights_hash}+{self.head_hash}".encode()).hexdigest()[:16]

    def __repr__(self) -> str:
        return f"HeadFeaturizer(base={type(self.base).__name__} {self.base.weights_hash[:12]}, head {self.head_hash})"

    def feature_maps(self, images: np.ndarray, depths: Any = None, cameras: Any = None) -> torch.Tensor:
        with torch.no_grad():
            f = self.base.feature_maps(images, depths, cameras)
            B, _, h, w = f.shape
            pos = None
            if self.head.config.position_freqs:  # each cell's own crop position
                rc = np.argwhere(np.ones((h, w), dtype=bool))  # row-major (row, col)
                pos = torch.from_numpy(patch_positions(rc, (h, w))).view(1, h, w, 2).to(f.device).expand(B, h, w, 2)
            return self.head(f.permute(0, 2, 3, 1), pos).permute(0, 3, 1, 2).contiguous()


def default_head_path() -> Path:
    return Path(__file__).resolve().parent.parent / "assets" / DEFAULT_HEAD_FILE


def save_head(head: RetrievalHead, path: str | Path, base_weights_hash: str,
              meta: Mapping[str, Any] | None = None) -> Path:
    """Write ``head`` (for the feature model of ``base_weights_hash``) to ``path`` (atomic)."""
    blob = {"format": FORMAT, "version": FORMAT_VERSION, "config": head.config.to_dict(),
            "state_dict": {k: v.detach().cpu() for k, v in head.state_dict().items()},
            "base_weights_hash": str(base_weights_hash), "head_hash": head.digest(), "meta": dict(meta or {})}
    return save_torch_atomic(blob, path)


def read_head_file(path: str | Path) -> dict[str, Any]:
    """The checked contents of a head file (``InputError`` naming the file when it is not one)."""
    p = Path(path)
    blob = load_torch_file(p, "retrieval head file")
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise InputError(f"retrieval head {p}: not a sufleca retrieval head (format {blob.get('format')!r})"
                         if isinstance(blob, dict) else f"retrieval head {p}: not a sufleca retrieval head")
    if blob.get("version") != FORMAT_VERSION:
        raise InputError(f"retrieval head {p}: version {blob.get('version')!r}, this sufleca reads {FORMAT_VERSION}")
    return blob


def load_head(path: str | Path, base: DenseFeaturizer, quiet: bool = False,
              blob: Mapping[str, Any] | None = None) -> HeadFeaturizer:
    """The head in ``path`` on top of ``base``; ``StaleCacheError`` when it was trained on another model.

    ``blob``: the file's contents when the caller has read them already (``read_head_file``).
    Prints one line to stderr naming the file and the hashes (loud weight loading) unless ``quiet``.
    """
    p = Path(path)
    blob = read_head_file(p) if blob is None else blob
    if blob["base_weights_hash"] != base.weights_hash:
        raise StaleCacheError(f"retrieval head {p}: trained on feature model {blob['base_weights_hash']}, "
                              f"not on the loaded one ({base.weights_hash})")
    head = RetrievalHead(RetrievalHeadConfig.from_dict(blob["config"]))
    try:
        head.load_state_dict(blob["state_dict"])
    except RuntimeError as exc:
        raise InputError(f"retrieval head {p}: weights do not fit its config ({str(exc).splitlines()[0]})") from None
    feat = HeadFeaturizer(base, head)
    feat.head_path = str(p.resolve())
    if not quiet:
        print(f"sufleca: loaded retrieval head {p} (on feature model {base.weights_hash}, head {feat.head_hash})",
              file=sys.stderr)
    return feat


def _auto_featurizer(base: DenseFeaturizer) -> tuple[DenseFeaturizer, str | None]:
    """``--head auto`` for ``base``: the shipped head when it was trained on ``base``, else ``base``
    itself with a one-line note saying why (None when the head is used)."""
    p = default_head_path()
    if not p.is_file():
        return base, f"no shipped retrieval head at {p}: retrieval uses the feature model's own descriptors"
    blob = read_head_file(p)
    if blob["base_weights_hash"] != base.weights_hash:  # another model: its own descriptors
        return base, (f"the shipped retrieval head is for feature model {blob['base_weights_hash']}, not "
                      f"{base.weights_hash}: retrieval uses this model's own descriptors (--head none to say so, "
                      "or train a head: sufleca index train-head)")
    return load_head(p, base, blob=blob), None


def print_note(note: str | None) -> None:
    """Print a featuriser choice's note (``featurizer_and_note``) to stderr, one line; nothing for None."""
    if note:
        print(f"sufleca: note: {note}", file=sys.stderr)


def retrieval_featurizer(base: DenseFeaturizer, head: str | Path | None = "auto") -> DenseFeaturizer:
    """The featuriser retrieval uses on top of ``base``.

    head: ``"none"`` -> ``base`` itself; a path -> that head (must match ``base``); ``"auto"`` (or
    None) -> the shipped head when it was trained on ``base`` (the default model), else ``base``
    with a one-line note on stderr saying so.
    """
    feat, note = featurizer_and_note(base, head)
    print_note(note)
    return feat


def featurizer_and_note(base: DenseFeaturizer, head: str | Path | None) -> tuple[DenseFeaturizer, str | None]:
    """``retrieval_featurizer`` without printing: the featuriser and its note (None when there is none)."""
    if head in (None, "auto"):
        return _auto_featurizer(base)
    if head == "none":
        return base, None
    return load_head(head, base), None


SHIPPED_HEAD = "<shipped>"  # what an index records as head_path for the packaged head file


def head_reference(head_path: str | Path) -> str:
    """What an index manifest records for the head file it was built with: ``SHIPPED_HEAD`` for the
    packaged head (so that no machine's install path is written), else the path as resolved."""
    p = Path(head_path).resolve()
    return SHIPPED_HEAD if p == default_head_path().resolve() else str(p)


def resolve_head_reference(ref: str) -> Path:
    """The head file of a manifest's ``head_path`` (``head_reference``'s inverse)."""
    return default_head_path() if ref == SHIPPED_HEAD else Path(ref)


def featurizer_for_index(base: DenseFeaturizer, index_meta: Mapping[str, Any], head: str | Path | None = "auto"
                         ) -> DenseFeaturizer:
    """The featuriser that reads an index whose manifest ``meta`` it is given (``RetrievalIndex.meta``).

    head ``"auto"``: ``base`` itself when the index was built without a head, else the head file the
    index records (``meta["head_path"]``) when it still exists, else ``retrieval_featurizer(base)``
    (the index's own check then refuses a mismatch); any other ``head`` as ``retrieval_featurizer``.
    """
    feat, note = featurizer_and_note_for_index(base, index_meta, head)
    print_note(note)
    return feat


def featurizer_and_note_for_index(base: DenseFeaturizer, index_meta: Mapping[str, Any], head: str | Path | None
                                  ) -> tuple[DenseFeaturizer, str | None]:
    """``featurizer_for_index`` without printing: the featuriser and its note (None when there is none)."""
    if head in (None, "auto"):
        if base.weights_hash == index_meta.get("weights_hash"):
            return base, None
        recorded = index_meta.get("head_path")
        if recorded and resolve_head_reference(recorded).is_file():
            return load_head(resolve_head_reference(recorded), base), None
    return featurizer_and_note(base, head)
