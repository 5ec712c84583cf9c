# Ablation: M = 8 references (the runner renders them into runs/demo/refs_M8)  [ablation II]
# Everything else is the `just demo` training (configs/demo/train.yaml: same data, 1600 steps),
# whose run is the baseline. Run: just ablation refs_m8   (train + eval on both test scenes +
# feature report; longer: just ablation refs_m8 optim.steps=4000). Table: just ablation-table
out: runs/ablations/refs_m8
data:
  dataset: data/demo
  split: train_pbr
  refs: runs/demo/refs_M8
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
  lr: 1.0e-3                # learning-speed harness: better G_q than 4e-4 at equal time
  steps: 1600
  batch_size: 16
  warmup_steps: 50
aug:
  occlusion: true
  dzi: true
  color: true
seed: 0
log_every: 10
ckpt_every: 50
