# MRPE training, CPU default (python -m mrpe_dr.train / just train). Keys: python -m mrpe_dr.train --help
out: runs/train
data:
  dataset: data/synth
  split: train_pbr
  refs: runs/refs/synth_train_pbr_M4     # `just render-refs` output
  min_visib_fract: 0.2
  num_workers: 1
model:
  extractor:
    backbone: resnet        # narrow CPU encoder at 128x128 (features 64x64)
    input_size: 128
    n_freqs: 5
    per_object: tail        # own 64x64 decoder end per object (issue 28); none: paper's shared one
  n_iters_train: 2
  n_iters_test: 4
  precision: auto           # bf16 autocast where the CPU has AMX / AVX-512 BF16 (~1.8x), else fp32
  channels_last: true
optim:
  lr: 2.0e-4
  steps: 3000
  batch_size: 16
aug:
  occlusion: true
  dzi: true
  color: true
seed: 0
device: cpu
