# The long run of issue 15 item 6: the bench-lm recipe (configs/bench/train.yaml) with a 4x time
# budget, 480 minutes of training time, so the learning curve shows where the recipe converges and
# at which point each target would be met. One cosine schedule over the whole 8 hours (not the
# 2-hour run resumed: that would restart the schedule). Stop and resume it as often as needed
# (`just bench-lm-long` again continues from runs/bench_long/train/last.pt; checkpoints every 100
# steps); snapshots every 1000 steps feed `just learning-curve`.
out: runs/bench_long/train
data:
  dataset: data/bench
  split: train_pbr
  refs: runs/bench_long/refs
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
  steps: 80000
  batch_size: 16
  warmup_steps: 50
  grad_clip_per_part: true      # the heads' gradient does not scale the extractor's (fifteenth step)
  time_budget_min: 480
aug:                            # off on the bench (issue 28, sixteenth to eighteenth steps): its test
  occlusion: false              # images come from the training's renderer with ground-truth or 10 %-
  dzi: false                    # shifted boxes; on real images keep them on (configs/train.yaml)
  color: false
seed: 0
log_every: 10
ckpt_every: 100
snapshot_every: 1000  # weights every 1000 steps in train/snapshots, for `just learning-curve`
