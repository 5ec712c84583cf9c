# Benchmark training: the CPU default network and the bench-one recipe (lr 1e-3, live LeakyReLU
# heads, bf16 where the CPU has it), batch 16, for 120 minutes of training time, the issue's 2-hour
# budget (the schedule runs over the time; `steps` is only an upper bound). The 2026-12-14 run had
# 5000 steps at lr 4e-4 (110 min, fp32, ReLU heads that died).
# Since 2026-12-25 with the pose heads detached and clipped on their own and no augmentation: at
# 110 min (8233 steps, Zen 5 EPYC, fp32) MRPE 48.5 % LM-like, 24.2 % on the asymmetric objects
# (one seed; docs/results.md, eighteenth step). The earlier recipe: add model.heads_detach_features=
# false optim.grad_clip_per_part=false aug.occlusion=true aug.dzi=true aug.color=true.
out: runs/bench/train
data:
  dataset: data/bench
  split: train_pbr
  refs: runs/bench/refs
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
  heads_detach_features: true   # the pose losses train the heads alone (issue 28, fourteenth step)
optim:
  lr: 1.0e-3
  steps: 20000
  batch_size: 16
  warmup_steps: 50
  grad_clip_per_part: true      # the heads' gradient does not scale the extractor's (fifteenth step)
  time_budget_min: 120
aug:                            # off on the bench (issue 28, sixteenth to eighteenth steps): its test
  occlusion: false              # images come from the training's renderer with ground-truth or 10 %-
  dzi: false                    # shifted boxes; on real images keep them on (configs/train.yaml)
  color: false
seed: 0
log_every: 10
ckpt_every: 100
snapshot_every: 500  # weights every 500 steps in train/snapshots, for `just learning-curve`
