# bench-one dataset: one asymmetric procedural object (2, the drill) in every image, with 3-8
# distractor primitives; 2000 train_pbr images (2000 training instances, ~1.7x bench-lm's
# per-object count), 100 LM-like + 50 LM-O-like test images, 640x480, 4 spp (~20 min on 2 cores).
out_dir: data/bench_one
seed: 2
objects: procedural
obj_ids: [2]
depth_scale: 0.1
render:
  spp: 4
  max_depth: 3
train_pbr:
  num_images: 2000
  images_per_scene: 1000
  targets: [1, 1]
  distractors: [3, 8]
test:
  lm_images: 100
  lmo_images: 50
  lm_distractors: [2, 4]
