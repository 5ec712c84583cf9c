# mrpe_dr tasks. Every program takes --config FILE and key=value overrides; `--help` lists the keys.
python := if path_exists(".venv/bin/python") == "true" { ".venv/bin/python" } else { "python3" }

default:
    @just --list

# the whole pipeline on the embedded procedural objects: synth -> refs -> train (15-min budget) -> eval (~30 min on 2 cores; rerun resumes)
demo *ARGS:
    {{python}} -m mrpe_dr.demo {{ARGS}}

# synthetic BOP dataset from meshes (Mitsuba path tracer + exact masks/depth): just synth [key=value ...]
synth *ARGS:
    {{python}} -m mrpe_dr.synth --config configs/synth.yaml {{ARGS}}

# offline references (FPS over training poses + rendered features): just render-refs dataset=DIR [key=value ...]
render-refs *ARGS:
    {{python}} -m mrpe_dr.refs --config configs/refs.yaml {{ARGS}}

# train MRPE (CPU default; device=cuda on a GPU): just train [key=value ...]
train *ARGS:
    {{python}} -m mrpe_dr.train --config configs/train.yaml {{ARGS}}

# evaluate a checkpoint or score a results CSV: just eval --dataset DIR --checkpoint CKPT --out OUT
eval *ARGS:
    {{python}} -m mrpe_dr.eval --config configs/eval.yaml {{ARGS}}

# poses for one image: just predict --image IMG --K K.json --boxes BOXES.json --checkpoint CKPT --models DIR [--out runs/predict]
predict *ARGS:
    {{python}} -m mrpe_dr.predict {{ARGS}}

# write the shipped model (mrpe_dr/weights/procedural9.pt, fp16, <= 40 MB, + sidecar .json) from a trained checkpoint: just ship-model --checkpoint CKPT [--eval-dir DIR ...]
ship-model *ARGS:
    {{python}} -m mrpe_dr.weights.ship {{ARGS}}

# run the test suite (fails on no tests collected)
test *ARGS:
    {{python}} -m pytest -q {{ARGS}} || { rc=$?; [ $rc -eq 5 ] && echo "no tests collected" >&2; exit $rc; }

# render benchmark: views/s against Open3D (needs the bench extra: EXTRAS=dev,bench ./setup.sh)
bench-render *ARGS:
    {{python}} bench/render.py {{ARGS}}

# training-step benchmark: seconds per step by stage (needs the demo data: just demo)
bench-train *ARGS:
    {{python}} bench/train.py {{ARGS}}

# synthetic-data benchmark: images per second at 640x480
bench-synth *ARGS:
    {{python}} bench/synth.py {{ARGS}}

# all benchmarks
bench: bench-render bench-synth bench-train

# benchmark run on the procedural objects: synth (2000 images) -> refs -> train (~2 h) -> eval LM-like, LM-O-like, PnP
bench-lm *ARGS:
    {{python}} -m mrpe_dr.demo --data data/bench --out runs/bench --synth-config configs/bench/synth.yaml --train-config configs/bench/train.yaml {{ARGS}}

# the same run (shared with bench-lm; resumes), read for the LM-O-like scene
bench-lmo *ARGS: (bench-lm ARGS)

# curve afterwards: just learning-curve runs/bench_long/train/snapshots runs/bench_long/train/last.pt --out runs/bench_long/curve
# the long run (issue 15 item 6): bench-lm's data and recipe for 480 min of training (~8 h); stop any time, rerun to resume
bench-lm-long *ARGS:
    {{python}} -m mrpe_dr.demo --data data/bench --out runs/bench_long --synth-config configs/bench/synth.yaml --train-config configs/bench/train_long.yaml {{ARGS}}

# benchmark run on the 21 YCB-Video meshes of ../shared/data/ycbv_models (skipped where absent)
bench-ycbv *ARGS:
    @if [ -d ../shared/data/ycbv_models ]; then {{python}} -m mrpe_dr.demo --data data/bench_ycbv --out runs/bench_ycbv --synth-config configs/bench/synth_ycbv.yaml --train-config configs/bench/train_ycbv.yaml {{ARGS}}; else echo "bench-ycbv: skipped, ../shared/data/ycbv_models is absent"; fi

# benchmark run on one asymmetric object (the drill) in every image: synth (2000 images) -> refs -> train (~2 h) -> eval
bench-one *ARGS:
    {{python}} -m mrpe_dr.demo --data data/bench_one --out runs/bench_one --synth-config configs/bench/synth_one.yaml --train-config configs/bench/train_one.yaml {{ARGS}}

# learning per wall-clock: train NAME for --minutes (default 20) on the demo data, then G_q and ADD(-S) on fixed test data: just learning-speed --name X [--minutes M] [key=value ...]
learning-speed *ARGS:
    {{python}} bench/learning_speed.py {{ARGS}}

# can the extractor fit a fixed set? nine objects against one, per set size / width / per-object mode: just fit-test --name X [--per-object 256] [--objs 2] [--mode tail]; --table lists the runs
fit-test *ARGS:
    {{python}} bench/fit_test.py {{ARGS}}

# where a training step's time goes: torch.profiler, FLOPs per sample, GFLOP/s (needs the demo data)
profile-step *ARGS:
    {{python}} bench/profile_step.py {{ARGS}}

# AdamW's update of the whole network: the default implementation against the fused kernel (optim.fused)
bench-optimizer *ARGS:
    {{python}} bench/optimizer_step.py {{ARGS}}

# one of the paper's ablations on the demo data (after `just demo`, the baseline): just ablation NAME [key=value ...]
ablation NAME *ARGS:
    {{python}} bench/ablations.py run {{NAME}} {{ARGS}}

# table of the demo baseline and the ablations run so far (ADD(-S), pose errors, feature quality)
ablation-table *NAMES:
    {{python}} bench/ablations.py table {{NAMES}}

# accuracy at several checkpoints of a run: just learning-curve runs/bench/train/snapshots --out runs/bench/curve
learning-curve *ARGS:
    {{python}} bench/learning_curve.py {{ARGS}}

# feature quality of a checkpoint's G_q (coordinate error in mm, mask IoU): just eval-features --checkpoint CKPT --dataset DIR
eval-features *ARGS:
    {{python}} -m mrpe_dr.eval.features {{ARGS}}

# does the refinement refine? pose error per stage and the refinement head's answer to known errors: just eval-refine --checkpoint CKPT --dataset DIR
eval-refine *ARGS:
    {{python}} -m mrpe_dr.eval.refine {{ARGS}}

# over- or under-fitting? the training losses on training and on held-out crops, per object: just eval-losses --checkpoint CKPT
eval-losses *ARGS:
    {{python}} -m mrpe_dr.eval.losses {{ARGS}}
