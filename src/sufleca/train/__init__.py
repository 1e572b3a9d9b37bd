"""Training of the feature model with the binned, symmetry-aware NOC loss (docs/method.md, Feature model).

Samples are square crops around each annotated object's input mask (``models.base.square_crop_box``
with margin 0.15: exactly what the pipeline featurises), resized to the model's input size, with a
small random jitter of the box (scale and shift) and colour jitter; no flips (they would change the
handedness of the NOC). Every annotated pixel of a crop is supervised, grouped by instance for the
symmetry-aware minimum.

Schedule per step: linear warm-up ``lr_start -> lr_peak`` over ``warmup_epochs``, then cosine decay to
``lr_end`` at the last step. AdamW with ``weight_decay`` on conv/linear weights and none on biases and
normalisation parameters. Checkpoints hold model, optimiser, scheduler, step and RNG states; a resumed
run continues the same schedule and the same sample order (both derive from the seed and the step).

Single process: ``train(cfg)``. Several processes: ``torchrun --nproc_per_node N -m sufleca train
CONFIG`` (``launch`` reads RANK / WORLD_SIZE / LOCAL_RANK and starts ``torch.distributed`` with gloo
on the CPU, nccl on CUDA); each rank reads its share through a ``DistributedSampler``.

Modules: ``config`` (``TrainConfig``), ``crops`` (crop sets of frames and object renders),
``augment`` (training batches), ``evaluate`` (validation NOC error), ``schedule`` (learning rate,
parameter groups), ``checkpoint``, ``loop`` (``train``, ``launch``). Everything public is
re-exported here.
"""

from .augment import augment_batch
from .checkpoint import CHECKPOINT_FORMAT, load_checkpoint, rng_state, save_checkpoint, set_rng_state
from .config import TrainConfig
from .crops import (
    MAX_INSTANCES,
    NORMAL_QUANT,
    OBJECT_CHUNK,
    CropSet,
    CropSettings,
    build_crop_set,
    concat_crop_sets,
    crop_frame_object,
    crop_set_from_dataset,
    frame_crops,
    object_crop_set,
    stack_crops,
)
from .evaluate import evaluate_noc
from .loop import TrainResult, crop_sets, launch, step_generator, symmetry_floor, train, train_context
from .schedule import lr_at, param_groups

__all__ = [
    "CHECKPOINT_FORMAT", "MAX_INSTANCES", "NORMAL_QUANT", "OBJECT_CHUNK", "CropSet", "CropSettings", "TrainConfig",
    "TrainResult", "augment_batch", "build_crop_set", "concat_crop_sets", "crop_frame_object", "crop_set_from_dataset",
    "crop_sets", "evaluate_noc", "frame_crops", "launch", "load_checkpoint", "lr_at", "object_crop_set",
    "param_groups", "rng_state", "save_checkpoint", "set_rng_state", "stack_crops", "step_generator",
    "symmetry_floor", "train", "train_context",
]
