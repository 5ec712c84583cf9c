# Benchmark dataset (bench-ycbv): the 21 YCB-Video meshes (../shared/data/ycbv_models), 2000 train_pbr images,
# 105 LM-like + 100 LM-O-like test images, 640x480, 4 spp (~35 min on 2 cores, 1.05 images/s).
out_dir: data/bench_ycbv
seed: 1
objects: ycbv
depth_scale: 0.1
render:
  spp: 4
  max_depth: 3
train_pbr:
  num_images: 2000
  images_per_scene: 1000
test:
  lm_images: 105
  lmo_images: 100
