"""Render benchmark: mrpe_dr's batched Mitsuba/Dr.Jit FeatureRenderer against Open3D's
RaycastingScene on the same mesh and the same rays.

What is timed (median over repeats, each repeat with new random poses):

* ours: one ``FeatureRenderer.render(obj_ids, R, t, K, H, W)`` call, end to end (per-view buffer
  from the torch poses, ray generation, ``ray_intersect_preliminary``, coords / masks / depth,
  the (B, C, H, W) torch tensors).
* Open3D (``open3d.t.geometry.RaycastingScene.cast_rays``, all threads): only the cast of the same
  precomputed object-frame rays (directions with camera z = 1, so ``t_hit`` is the depth) and the
  conversion of ``t_hit`` to the same outputs (coords, mask, depth; numpy). Its ray generation
  is *not* timed, which favours Open3D.

``ratio`` = median over repeats of ``t_open3d / t_ours``, the two timed back to back on the same
poses (> 1: we are faster). Compile time (first call of a fresh renderer
at each resolution) and the number of kernels compiled after warm-up (should be 0) are reported
apart, from Dr.Jit's kernel history. The last line printed is one JSON object.

Usage: ``python bench/render.py [--repeats N] [--quick]`` (``just bench-render``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import mrpe_dr  # noqa: E402,F401  (selects a usable libLLVM before Dr.Jit is imported)
from mrpe_dr.render import ensure_variant  # noqa: E402

ensure_variant()

import drjit as dr  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import trimesh  # noqa: E402

from mrpe_dr.geometry.camera import camera_rays  # noqa: E402
from mrpe_dr.geometry.rotations import random_rotations  # noqa: E402
from mrpe_dr.render import FeatureRenderer  # noqa: E402

OBJ = 1


def test_mesh() -> trimesh.Trimesh:
    """LINEMOD-size test object: a 10 cm torus with ~12k faces."""
    return trimesh.creation.torus(major_radius=0.035, minor_radius=0.015, major_sections=128,
                                  minor_sections=48)


def make_views(B: int, size: int, seed: int):
    """Random rotations, the object ~0.5 m away near the optical axis, a crop-like K (fx != fy,
    principal point off centre)."""
    g = torch.Generator().manual_seed(seed)
    R = random_rotations(B, dtype=torch.float64, generator=g)
    t = torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64) + torch.randn(B, 3, generator=g,
                                                                        dtype=torch.float64) * \
        torch.tensor([0.01, 0.01, 0.03], dtype=torch.float64)
    # zoom-in crops are 1.5x the object's box: the 10 cm object spans ~2/3 of the image at 0.5 m
    f = size * 0.5 / (1.5 * 0.1)
    K = torch.zeros(B, 3, 3, dtype=torch.float64)
    K[:, 0, 0] = f * (1.0 + 0.05 * torch.rand(B, generator=g, dtype=torch.float64))
    K[:, 1, 1] = f * (1.0 + 0.05 * torch.rand(B, generator=g, dtype=torch.float64))
    K[:, 0, 2] = size / 2 + torch.randn(B, generator=g, dtype=torch.float64)
    K[:, 1, 2] = size / 2 + torch.randn(B, generator=g, dtype=torch.float64)
    K[:, 2, 2] = 1.0
    return R, t, K


class Open3DPeer:
    def __init__(self, mesh: trimesh.Trimesh, center: np.ndarray, scale: float):
        import open3d as o3d

        self.o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                                 o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
        self.center = center.astype(np.float32)
        self.inv_s = np.float32(1.0 / scale)

    def rays(self, R, t, K, size: int) -> np.ndarray:
        o, d, _ = camera_rays(K, R, t, size, size, normalize=False)  # camera z of d = 1
        return np.ascontiguousarray(torch.cat([o, d], -1).to(torch.float32).numpy())

    def render(self, rays: np.ndarray) -> dict[str, np.ndarray]:
        B, H, W, _ = rays.shape
        res = self.scene.cast_rays(self.o3d.core.Tensor(rays))
        lam = res["t_hit"].numpy()  # (B, H, W), inf on a miss
        hit = np.isfinite(lam)
        lam0 = np.where(hit, lam, 0.0).astype(np.float32)
        p = rays[..., :3] + lam0[..., None] * rays[..., 3:]
        coords = np.where(hit[..., None], (p - self.center) * self.inv_s, 0.0)
        return {"coords": np.ascontiguousarray(coords.transpose(0, 3, 1, 2), dtype=np.float32),
                "mask": hit[:, None].astype(np.float32), "mask_visib": hit[:, None].astype(np.float32),
                "depth": lam0[:, None]}


_COLD = r"""
import json, sys, time
sys.path.insert(0, {root!r})
sys.argv = ["cold"]
import render as bench
import mrpe_dr
from mrpe_dr.render import ensure_variant
ensure_variant()
import drjit as dr
from mrpe_dr.render import FeatureRenderer
dr.set_flag(dr.JitFlag.KernelHistory, True)
fr = FeatureRenderer({{1: bench.test_mesh()}})
out = {{}}
for size in (64, 128):
    R, t, K = bench.make_views(64, size, seed=1)
    dr.kernel_history()
    t0 = time.perf_counter(); fr.render([1] * 64, R, t, K, size, size); t1 = time.perf_counter()
    ks = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    R, t, K = bench.make_views(64, size, seed=2)
    t2 = time.perf_counter(); fr.render([1] * 64, R, t, K, size, size); t3 = time.perf_counter()
    out[size] = {{"first_ms": (t1 - t0) * 1e3, "second_ms": (t3 - t2) * 1e3,
                 "compiled": sum(1 for k in ks if not k["cache_hit"] and not k["cache_disk"]),
                 "codegen_backend_ms": sum(k["codegen_time"] + k["backend_time"] for k in ks)}}
print("COLD", json.dumps(out))
"""


def cold_compile() -> dict | None:
    """First calls in a fresh process with an empty Dr.Jit kernel cache (HOME -> a temp folder;
    Dr.Jit keeps its on-disk cache in ~/.drjit)."""
    import subprocess
    import tempfile

    env = dict(os.environ)
    env.setdefault("XDG_CACHE_HOME", os.path.join(os.path.expanduser("~"), ".cache"))
    with tempfile.TemporaryDirectory() as home:
        env["HOME"] = home
        code = _COLD.format(root=str(Path(__file__).resolve().parent))
        proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                              text=True, timeout=300)
    for line in proc.stdout.splitlines():
        if line.startswith("COLD "):
            return {int(k): v for k, v in json.loads(line[5:]).items()}
    print(f"cold-compile probe failed: {proc.stderr.strip()[-500:]}", file=sys.stderr)
    return None


def jit_kernels() -> list[dict]:
    return [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=0, help="repeats per case (0: by size)")
    ap.add_argument("--quick", action="store_true", help="fewer repeats (a smoke run)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 128])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 64, 256])
    ap.add_argument("--no-peer", action="store_true", help="skip Open3D")
    ap.add_argument("--no-cold", action="store_true", help="skip the cold-compile probe")
    args = ap.parse_args(argv)

    mesh = test_mesh()
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    t0 = time.perf_counter()
    fr = FeatureRenderer({OBJ: mesh})
    build_ms = (time.perf_counter() - t0) * 1e3
    c, s = fr.norm_params[OBJ]
    peer = None
    if not args.no_peer:
        try:
            peer = Open3DPeer(mesh, c, s)
        except ImportError as e:
            print(f"open3d unavailable ({e}); install the bench extra: EXTRAS=dev,bench ./setup.sh",
                  file=sys.stderr)
    load0 = os.getloadavg()[0]
    print(f"mesh: torus {len(mesh.faces)} faces, {mesh.extents.max() * 100:.1f} cm; "
          f"cpus={os.cpu_count()}; {platform.processor() or platform.machine()}; "
          f"variant {fr.variant}; scene build {build_ms:.1f} ms")

    result: dict = {}
    compile_info = {}
    recompiles = 0
    header = (f"{'res':>5} {'B':>4} | {'ours us/view':>12} {'views/s':>9} | "
              f"{'open3d us/view':>14} {'views/s':>9} | {'ratio':>6}")
    print(header)
    print("-" * len(header))
    for size in args.sizes:
        # first call at this resolution: kernel compilation (or a load from Dr.Jit's disk cache)
        dr.kernel_history()
        R, t, K = make_views(64, size, seed=size)
        t0 = time.perf_counter()
        fr.render([OBJ] * 64, R, t, K, size, size)
        first_ms = (time.perf_counter() - t0) * 1e3
        ks = jit_kernels()
        compile_info[size] = {
            "first_call_ms": round(first_ms, 2),
            "kernels": len(ks),
            "compiled": sum(1 for k in ks if not k.get("cache_hit") and not k.get("cache_disk")),
            "from_disk_cache": sum(1 for k in ks if k.get("cache_disk")),
            "codegen_backend_ms": round(sum(k.get("codegen_time", 0.0) + k.get("backend_time", 0.0)
                                            for k in ks), 2),
        }
        warm_hashes = {k["hash"] for k in ks}
        for B in args.batches:
            n_rep = args.repeats or (3 if args.quick else max(7, min(60, 4096 // B)))
            if args.quick:
                n_rep = min(n_rep, 3)
            views = [make_views(B, size, seed=1000 * B + size + i) for i in range(n_rep + 1)]
            rays = [peer.rays(R, t, K, size) for R, t, K in views] if peer is not None else None
            dr.kernel_history()
            fr.render([OBJ] * B, *views[0], size, size)  # warm-up at this B (no compile expected)
            if peer is not None:
                peer.render(rays[0])
            # interleaved, so that both see the same machine load (2 shared cores here)
            ours, theirs = [], []
            for i in range(1, n_rep + 1):
                t0 = time.perf_counter()
                out = fr.render([OBJ] * B, *views[i], size, size)
                _ = out["coords"].data_ptr()
                ours.append(time.perf_counter() - t0)
                if peer is not None:
                    t0 = time.perf_counter()
                    peer.render(rays[i])
                    theirs.append(time.perf_counter() - t0)
            ks = jit_kernels()
            recompiles += sum(1 for k in ks if k["hash"] not in warm_hashes)
            t_ours = statistics.median(ours)
            key = f"{size}_b{B}"
            result[f"us_per_view_{key}"] = round(t_ours / B * 1e6, 2)
            line = f"{size:>5} {B:>4} | {t_ours / B * 1e6:>12.1f} {B / t_ours:>9.0f} | "
            if peer is not None:
                t_peer = statistics.median(theirs)
                ratio = statistics.median([b / a for a, b in zip(ours, theirs)])
                result[f"peer_us_per_view_{key}"] = round(t_peer / B * 1e6, 2)
                result[f"ratio_vs_peer_{key}"] = round(ratio, 3)
                line += f"{t_peer / B * 1e6:>14.1f} {B / t_peer:>9.0f} | {ratio:>6.2f}"
            else:
                line += f"{'-':>14} {'-':>9} | {'-':>6}"
            print(line, flush=True)
    # an agreement check on one batch, so the timed outputs are known to be the same
    if peer is not None:
        R, t, K = make_views(8, 64, seed=7)
        a = fr.render([OBJ] * 8, R, t, K, 64, 64)
        b = peer.render(peer.rays(R, t, K, 64))
        m = (a["mask"].numpy() > 0.5) & (b["mask"] > 0.5)
        iou = m.sum() / ((a["mask"].numpy() > 0.5) | (b["mask"] > 0.5)).sum()
        dc = float(np.abs(a["coords"].numpy() - b["coords"])[np.repeat(m, 3, 1)].max())
        print(f"agreement with Open3D (64x64, B=8): mask IoU {iou:.5f}, max |coords diff| {dc:.2e}")
        result["peer_mask_iou"] = round(float(iou), 6)
    for size, info in compile_info.items():
        print(f"first call {size}x{size} B=64: {info['first_call_ms']:.1f} ms, {info['kernels']} kernel(s), "
              f"{info['compiled']} compiled, {info['from_disk_cache']} from Dr.Jit's disk cache, "
              f"codegen+backend {info['codegen_backend_ms']:.1f} ms")
    cold = None if args.no_cold else cold_compile()
    if cold:
        for size, c in cold.items():
            print(f"cold first call {size}x{size} B=64 (empty kernel cache, fresh process): "
                  f"{c['first_ms']:.1f} ms ({c['compiled']} kernel(s) compiled, codegen+backend "
                  f"{c['codegen_backend_ms']:.1f} ms); second call {c['second_ms']:.1f} ms")
            result[f"cold_first_call_ms_{size}"] = round(c["first_ms"], 2)
            result[f"cold_compile_ms_{size}"] = round(c["codegen_backend_ms"], 2)
    print(f"kernels compiled after warm-up (new poses, K, B): {recompiles}")
    print(f"load average (1 min) at start / end: {load0:.2f} / {os.getloadavg()[0]:.2f} "
          f"on {os.cpu_count()} cpus")
    result.update({f"first_call_ms_{k}": v["first_call_ms"] for k, v in compile_info.items()})
    result["recompiles_after_warmup"] = recompiles
    result["faces"] = int(len(mesh.faces))
    result["cpus"] = os.cpu_count()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
