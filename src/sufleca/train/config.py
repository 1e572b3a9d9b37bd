"""The settings of one training run (``TrainConfig``; YAML through ``from_yaml``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import yaml

from ..config import ConfigBase, check_field
from ..data.objects import ObjectRenderConfig
from ..errors import ConfigError
from ..models.feature_model import FeatureModelConfig


@dataclasses.dataclass(frozen=True)
class TrainConfig(ConfigBase):
    """Everything one training run depends on (YAML: ``TrainConfig.from_yaml``; unknown keys fail).

    Optimisation defaults are docs/method.md, Feature model's; ``configs/default.yaml`` sets the values used for the
    shipped model. ``warmup_epochs`` may be fractional; ``max_steps`` (tests) caps the run.
    """

    train_data: str = ""
    val_data: str | None = None
    out_dir: str = "runs/default"
    model: FeatureModelConfig = dataclasses.field(default_factory=FeatureModelConfig)
    epochs: int = 10
    batch_size: int = 32
    lr_start: float = 1e-6
    lr_peak: float = 1.1e-4
    lr_end: float = 1e-6
    warmup_epochs: float = 1.0
    weight_decay: float = 3e-5
    grad_clip: float | None = None  # max gradient norm; None = no clipping
    noc_lambda: float = 0.33
    crop_margin: float = 0.15
    jitter_scale: float = 0.1  # box side scaled by U[1 - j, 1 + j]
    jitter_shift: float = 0.08  # box centre moved by U[-j, j] * side on each axis
    color_jitter: float = 0.25  # brightness, contrast, saturation factors in U[1 - c, 1 + c]
    min_object_pixels: int = 200  # objects with fewer annotated (input-mask) pixels are skipped
    loss_size: int | None = None  # target grid side for the loss; None = input_size / 2
    max_train_frames: int | None = None
    max_val_frames: int | None = None
    max_steps: int | None = None
    seed: int = 0
    num_threads: int = 2
    device: str = "cpu"
    log_every: int = 20
    checkpoint_every: int = 200  # steps between checkpoints (and at each epoch end)
    data_workers: int = 1  # processes reading frames and cutting crops
    cache_dir: str | None = None  # crop cache folder; None = <out_dir>/cache
    object_renders: int = 0  # object-centric renders added to the training crops (data.objects)
    # (fraction of the steps, k): until that fraction every instance is treated as at least k-fold
    # symmetric about up (an easier target first: NOCs up to a quarter / half turn), then as labelled
    symmetry_curriculum: tuple[tuple[float, int], ...] = ()
    object_render: ObjectRenderConfig = dataclasses.field(default_factory=ObjectRenderConfig)

    def __post_init__(self) -> None:
        n = type(self).__name__
        check_field(self.epochs >= 1, n, "epochs", self.epochs, "must be >= 1")
        check_field(self.batch_size >= 1, n, "batch_size", self.batch_size, "must be >= 1")
        check_field(0 < self.lr_start and 0 < self.lr_peak and 0 < self.lr_end, n, "lr_peak", self.lr_peak,
               "learning rates must be > 0")
        check_field(self.warmup_epochs >= 0, n, "warmup_epochs", self.warmup_epochs, "must be >= 0")
        check_field(self.weight_decay >= 0, n, "weight_decay", self.weight_decay, "must be >= 0")
        check_field(0 <= self.crop_margin < 2, n, "crop_margin", self.crop_margin, "must be in [0, 2)")
        check_field(0 <= self.jitter_scale < 0.5, n, "jitter_scale", self.jitter_scale, "must be in [0, 0.5)")
        check_field(0 <= self.jitter_shift < 0.5, n, "jitter_shift", self.jitter_shift, "must be in [0, 0.5)")
        check_field(0 <= self.color_jitter < 1, n, "color_jitter", self.color_jitter, "must be in [0, 1)")
        check_field(self.num_threads >= 1, n, "num_threads", self.num_threads, "must be >= 1")
        check_field(self.data_workers >= 1, n, "data_workers", self.data_workers, "must be >= 1")
        check_field(self.loss_size is None or self.loss_size >= 4, n, "loss_size", self.loss_size, "must be >= 4")
        check_field(self.max_steps is None or self.max_steps >= 1, n, "max_steps", self.max_steps, "must be >= 1")
        check_field(self.object_renders >= 0, n, "object_renders", self.object_renders, "must be >= 0")
        check_field(all(len(x) == 2 and 0 < x[0] <= 1 and int(x[1]) >= 1 for x in self.symmetry_curriculum)
               and list(self.symmetry_curriculum) == sorted(self.symmetry_curriculum), n, "symmetry_curriculum",
               self.symmetry_curriculum, "needs (fraction in (0, 1], k >= 1) pairs in increasing fraction")

    @classmethod
    def from_yaml(cls, path: str | Path, **overrides: Any) -> TrainConfig:
        """Read a YAML mapping; relative data paths stay relative to the working directory."""
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: file not found") from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: invalid YAML ({str(exc).splitlines()[0]})") from None
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping at the top level")
        return cls.from_dict(data, **overrides)
