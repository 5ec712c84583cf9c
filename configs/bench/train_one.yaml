# bench-one training: the CPU default network on one object (the drill), 5000 steps of batch 16.
out: runs/bench_one/train
data:
  dataset: data/bench_one
  split: train_pbr
  refs: runs/bench_one/refs
  min_visib_fract: 0.2
  num_workers: 1
model:
  extractor:
    backbone: resnet
    input_size: 128
    n_freqs: 5
  n_iters_train: 2
  n_iters_test: 4
  precision: auto           # bf16 autocast where the CPU has AMX / AVX-512 BF16 (~1.8x), else fp32
  channels_last: true
optim:
  lr: 4.0e-4
  steps: 5000
  batch_size: 16
  warmup_steps: 100
seed: 0
log_every: 10
ckpt_every: 100
snapshot_every: 500  # weights every 500 steps in train/snapshots, for `just learning-curve`
