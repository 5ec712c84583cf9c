# Ablation: M = 1 reference (the runner renders them into runs/demo/refs_M1)  [ablation II]
# Everything else is the `just demo` training (configs/demo/train.yaml: same data, 700 steps),
# whose run is the baseline. Run: just ablation refs_m1   (train + eval on both test scenes +
# feature report; longer: just ablation refs_m1 optim.steps=2400). Table: just ablation-table
out: runs/ablations/refs_m1
data:
  dataset: data/demo
  split: train_pbr
  refs: runs/demo/refs_M1
  min_visib_fract: 0.2
  num_workers: 1
model:
  extractor:
    backbone: resnet
    input_size: 128
    n_freqs: 5
  n_iters_train: 2
  n_iters_test: 4
optim:
  lr: 4.0e-4
  steps: 700
  batch_size: 16
  warmup_steps: 50
aug:
  occlusion: true
  dzi: true
  color: true
seed: 0
log_every: 10
ckpt_every: 50
