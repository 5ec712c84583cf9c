# Benchmark training: the CPU default network, 4000 steps of batch 16 (~1.9 h on 2 cores: 1.73 s
# of wall time per step measured, 2026-12-15). 4000, not bench-lm's 5000: with the YCB-V meshes a
# step takes longer than on the procedural objects (1.30 s), so 5000 steps would take ~2.4 h, over
# the 2-hour budget of a benchmark run.
out: runs/bench_ycbv/train
data:
  dataset: data/bench_ycbv
  split: train_pbr
  refs: runs/bench_ycbv/refs
  min_visib_fract: 0.2
  num_workers: 1
model:
  extractor:
    backbone: resnet
    input_size: 128
    n_freqs: 5
    per_object: tail        # own 64x64 decoder end per object (issue 28); none: paper's shared one
  n_iters_train: 2
  n_iters_test: 4
  precision: auto           # bf16 autocast where the CPU has AMX / AVX-512 BF16 (~1.8x), else fp32
  channels_last: true
optim:
  lr: 4.0e-4
  steps: 4000
  batch_size: 16
  warmup_steps: 100
seed: 0
log_every: 10
ckpt_every: 100
snapshot_every: 500  # weights every 500 steps in train/snapshots, for `just learning-curve`
