# A larger LM-like test for the bench (issue 28, nineteenth step): 500 images of the nine
# procedural objects, one target each, another seed than data/bench's, no training images
# (~4 min on 2 cores). The 99 LM-like targets of data/bench resolve ~7 points between two runs;
# these 500 resolve ~3 (one binomial standard error: 2.2 points at 47 %). Score a bench model
# with: python -m mrpe_dr.eval --config configs/eval.yaml --dataset data/bench_test500
#   --split test --checkpoint CKPT --out OUT "scene_ids=[1]" vsd=false method=mrpe
out_dir: data/bench_test500
seed: 2
objects: procedural
depth_scale: 0.1
render:
  spp: 4
  max_depth: 3
train_pbr:
  num_images: 0
test:
  lm_images: 500
  lmo_images: 0
