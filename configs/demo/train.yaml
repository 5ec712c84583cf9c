# `just demo` training: the CPU default network and schedule, shortened to a budget of 15 minutes
# of training on 2 cores on any CPU (the cosine runs over the time; a bf16 AMX Xeon does ~1600
# steps in it, an AVX2-only fp32 CPU ~700). `just demo --train-steps N`: exactly N steps instead.
out: runs/demo/train
data:
  dataset: data/demo
  split: train_pbr
  refs: runs/demo/refs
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
  lr: 1.0e-3                # learning-speed harness: better G_q than 4e-4 at equal time
  time_budget_min: 15       # minutes of step wall time, kept across resumes
  steps: 1600               # upper bound (a CPU faster than ~0.56 s/step stops here)
  batch_size: 16
  warmup_steps: 50
aug:
  occlusion: true
  dzi: true
  color: true
seed: 0
log_every: 10
ckpt_every: 50
