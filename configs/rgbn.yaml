# The rgbn feature model (RGB + depth normals as input; docs/method.md, Feature model inputs),
# trained as the shipped default (configs/default.yaml) but for model.inputs and 10 epochs instead of 13 (the same training time):
#   sufleca data make --split train --n 2500 --seed 1 --degrade mono --out ../datasets/train
#   sufleca data make --split val --n 150 --seed 2 --degrade mono --out ../datasets/val
#   OMP_WAIT_POLICY=PASSIVE sufleca train configs/rgbn.yaml
# Paths are relative to the working directory (the repository root). The small CNN trains from
# scratch, end to end; the learning rate is higher than the paper's 1.1e-4 (which is for a frozen
# pretrained encoder with only the DPT head trained): a from-scratch CNN needs ~1e-3 with AdamW.
# Curriculum (README, "The default model"): the room crops are mixed with 16,000 object-centric renders
# (data.objects, generated and cached by the train command), and the loss first treats every
# object as 4-fold, then 2-fold symmetric about up (NOCs up to a quarter / half turn, learnt in a
# few hundred steps) before the labelled symmetries. BatchNorm and a NOC head on the raw DPT
# features learn faster from scratch than GroupNorm and unit descriptors.
train_data: ../datasets/train
val_data: ../datasets/val
out_dir: runs/rgbn
model:
  encoder: small_cnn
  input_size: 128
  dim: 64
  n_bins: 32
  hidden: 64
  noc_hidden: 64
  cnn_channels: [32, 64, 128, 192]
  cnn_blocks: [1, 2, 2, 1]
  norm: batch
  noc_input: features
  inputs: rgbn
object_renders: 16000
symmetry_curriculum: [[0.15, 4], [0.3, 2]]
epochs: 10  # 13 for the shipped rgb model; 10 rgbn epochs take about as long here (README, The rgbn model)
batch_size: 32
lr_start: 1.0e-6
lr_peak: 2.0e-3
lr_end: 1.0e-6
warmup_epochs: 0.3
weight_decay: 3.0e-5
noc_lambda: 0.33
crop_margin: 0.15
jitter_scale: 0.1
jitter_shift: 0.08
color_jitter: 0.25
min_object_pixels: 500
loss_size: 32
seed: 0
num_threads: 2
device: cpu
checkpoint_every: 100
data_workers: 2
