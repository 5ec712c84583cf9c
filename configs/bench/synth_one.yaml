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
  # with one target the camera frames that one object: at the default [0.45, 1.0] the training
  # views (camera z 392-609 mm, p5-p95) were closer than the LM-like test scene's (621-1053 mm)
  # and the 2026-12-17 run (e7e5bd1) extrapolated depth; [0.5, 1.8] covers ~320-1150 mm
  distance_scale: [0.5, 1.8]
test:
  lm_images: 100
  lmo_images: 50
  lm_distractors: [2, 4]
