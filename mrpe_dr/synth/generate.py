"""Synthetic BOP datasets rendered with Mitsuba 3: physically based RGB, exact masks and depth.

What one image is
    A floor (a square with a random procedural texture) in a world frame with z up, several target
    objects (the dataset's objects) and distractors (random primitives, not annotated) placed on or
    above it without interpenetration (rejection of overlapping bounding spheres; resting objects
    use trimesh's stable poses when scipy is available, otherwise a random orientation with the
    lowest vertex on the floor), a random environment map (sky/ground gradient with procedural
    noise: light *and* background), 1-2 point lights with random colour temperature and a camera
    on a hemisphere around the objects (random distance, elevation, azimuth, in-plane roll).

    * RGB: Mitsuba's ``path`` integrator (``render.spp``, ``render.max_depth``); objects use a
      ``principled`` BSDF whose base colour is the mesh attribute ``vertex_color`` (or the
      object's bitmap texture), with random roughness / specular per image. The linear image is
      exposed automatically (a random target for its 95th luminance percentile) and written as
      sRGB PNG.
    * Masks: ``mask`` is the amodal silhouette of the object alone at its GT pose, from
      :class:`mrpe_dr.render.FeatureRenderer` (exact ray casts through pixel centres).
      ``mask_visib`` is the modal one with all other targets, all distractors and the floor as
      occluders: the amodal pixels whose closest surface, in one pixel-centre ray cast of the
      full Mitsuba scene (the very scene the path tracer renders), is the object itself. This
      equals the FeatureRenderer's modal mask with every other surface as occluder
      (:meth:`Annotator.masks_fr_occluded`, compared in the tests) at a fraction of its cost
      (one ray per pixel for all instances instead of one per instance and occluder).
    * Depth: camera z of the closest surface of the full scene, ray cast through pixel centres in
      the very Mitsuba scene that the path tracer renders (``ray_intersect_preliminary``; the ray
      parameter is converted to z with the ray direction), 0 where a ray sees only the
      environment, and 0 (invalid) where z exceeds the 16-bit range of ``depth_scale``.

    The path tracer, the ray casts and the feature renderer share the camera convention of
    :mod:`mrpe_dr.geometry.mitsuba_camera` (OpenCV K, pixel (u, v) covers [u, u+1) x [v, v+1) and its
    centre ray passes through (u + 0.5, v + 0.5)): the RGB is pixel-aligned with the masks. The
    Mitsuba scene is built once in the *camera frame* (the ``mrpe_pinhole`` sensor stays at the
    identity; every image moves the vertices, lights and environment instead), so no kernel is
    recompiled between images (every per-image value enters it as an opaque Dr.Jit variable).
    The distractors are ``shapegroup`` instances (moving them only rebuilds the top-level BVH);
    the target objects are plain meshes re-posed by their vertices, because Mitsuba 3.9
    interpolates mesh attributes (vertex colours) wrongly on instanced meshes (a test guards it).

Speed
    With the defaults (640x480, ``spp`` 8, ``max_depth`` 3) about 1.1 images/s on 2 shared CPU
    cores (``bench/synth.py``): path tracing is ~70% of the time; ``render.spp=4`` roughly halves
    it at the cost of visibly noisier images.

Splits and modes
    ``train_pbr``: scenes of ``train_pbr.images_per_scene`` images (ids 000000, 000001, ...), each
    with ``train_pbr.targets`` targets and ``train_pbr.distractors`` distractors.
    ``test``: one scene per mode. Scene 000001 is ``lm`` (LM-like: one main target near the image
    centre, cycling through the objects, with ``visib_fract >= test.lm_min_visib`` and not
    truncated, other objects around it; ``test_targets_bop19.json`` lists only the main target,
    as LM does); scene 000002 is ``lmo`` (LM-O-like: many targets packed together, low cameras,
    distractors in front, so ``visib_fract`` reaches down to 0.1; the targets are the instances
    with ``visib_fract >= test.min_target_visib``).

Annotations (BOP, see ``docs/bop_datasets_format.md`` of bop_toolkit)
    ``scene_camera.json`` (``cam_K``, ``depth_scale``, ``cam_R_w2c``, ``cam_t_w2c``: world = the
    floor frame), ``scene_gt.json``, ``scene_gt_info.json``. As bop_toolkit's ``calc_gt_info``:
    ``px_count_all`` and ``bbox_obj`` come from the amodal silhouette on a canvas three times the
    image size in each direction (so they include the part of a truncated object outside the
    image and ``bbox_obj`` may extend past the image borders), ``px_count_valid`` counts the
    in-image amodal pixels with valid depth, ``px_count_visib`` the ``mask_visib`` pixels,
    ``visib_fract = px_count_visib / px_count_all``; boxes are ``calc_2d_bbox``'s ``[x, y,
    x_max - x_min, y_max - y_min]`` and ``[-1, -1, -1, -1]`` when empty. Instances with no pixel in
    the image are not annotated; fully occluded ones are. One instance per object per image.
    Besides BOP files: ``<scene>/scene_synth.json`` (per image: seed, mode, distractors, lights)
    and ``<out>/dataset_info.json`` (config, seeds, object names), ``<out>/synth_config.yaml``,
    ``<out>/<split>_contact_sheet.png``.

Resuming and seeds
    Every file is written atomically (temporary file + ``os.replace``). An image counts as done
    when its record is appended to ``<scene>/.synth_progress.jsonl`` (after its PNGs are written);
    the scene JSON files are rewritten atomically from these records every ``flush_every`` images
    and at the end. A rerun skips the done images and redoes the others (a torn last log line is
    ignored), so an interrupted run never leaves a half-written image behind. The random state of
    image ``im_id`` of scene ``scene_id`` of split ``split`` is
    ``SeedSequence([seed, crc32(split), scene_id, im_id])``; the renderer's state is fully reset
    per image, so a resumed run writes exactly the files of an uninterrupted one. Rerunning into an
    existing folder with a different config (other than image counts, splits and bookkeeping
    keys) is refused, and so is a second generator on the same folder (``<out>/.synth.lock``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import trimesh

import mrpe_dr  # noqa: F401  (selects a usable libLLVM before Dr.Jit is imported)
from mrpe_dr.config import ConfigError, save_resolved, to_dict
from mrpe_dr.data import bop

__all__ = [
    "CameraConfig", "RenderConfig", "PbrConfig", "TestConfig", "SynthConfig", "SynthError",
    "SynthObject", "Layout", "Placed", "load_objects", "make_distractor_bank", "floor_mesh",
    "image_seed", "SceneSampler", "MitsubaScene", "Annotator", "generate", "write_contact_sheet",
    "calc_2d_bbox", "blackbody_rgb", "DISTRACTOR_ID0", "FLOOR_ID", "TEST_SCENES",
]

#: FeatureRenderer ids of the distractor primitives (DISTRACTOR_ID0 + k) and of the floor.
DISTRACTOR_ID0 = 100_000
FLOOR_ID = 200_000
#: scene ids of the test split's modes
TEST_SCENES = {"lm": 1, "lmo": 2}
_PROGRESS = ".synth_progress.jsonl"
_FORMAT_VERSION = 1


class SynthError(ValueError):
    """Bad input to the generator (config, object source, existing output folder)."""


# ----------------------------------------------------------------------------------------------
# configuration
# ----------------------------------------------------------------------------------------------

def _check_range(name: str, r, lo: float | None = None, hi: float | None = None) -> None:
    if r[0] > r[1]:
        raise ValueError(f"key '{name}': expected [min, max] with min <= max, got {list(r)}")
    if lo is not None and r[0] < lo:
        raise ValueError(f"key '{name}': values must be >= {lo}, got {list(r)}")
    if hi is not None and r[1] > hi:
        raise ValueError(f"key '{name}': values must be <= {hi}, got {list(r)}")


@dataclass
class CameraConfig:
    width: int = field(default=640, metadata={"min": 8})
    """image width in pixels"""
    height: int = field(default=480, metadata={"min": 8})
    """image height in pixels"""
    fx: float = 572.4114
    """focal length x in pixels of an image of K_width x K_height (LINEMOD by default)"""
    fy: float = 573.57043
    """focal length y in pixels of an image of K_width x K_height"""
    cx: float = 325.2611
    """principal point x (pixels, pixel (u, v) covers [u, u+1)) of an image of K_width x K_height"""
    cy: float = 242.04899
    """principal point y of an image of K_width x K_height"""
    K_width: int = field(default=640, metadata={"min": 1})
    """width the K values refer to: K is scaled by width / K_width (x) and height / K_height (y)"""
    K_height: int = field(default=480, metadata={"min": 1})
    """height the K values refer to"""

    def validate(self) -> None:
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"key 'camera.fx'/'camera.fy': must be > 0, got {self.fx}, {self.fy}")

    def K(self) -> np.ndarray:
        """The 3x3 intrinsics of a width x height image (half-pixel convention: scaling the
        image plane maps pixel edges to pixel edges, so fx, cx scale by the same factor)."""
        sx, sy = self.width / self.K_width, self.height / self.K_height
        return np.array([[self.fx * sx, 0.0, self.cx * sx], [0.0, self.fy * sy, self.cy * sy],
                         [0.0, 0.0, 1.0]])


@dataclass
class RenderConfig:
    spp: int = field(default=8, metadata={"min": 1})
    """path-tracer samples per pixel (8: ~1 image/s at 640x480 on 2 cores)"""
    max_depth: int = field(default=3, metadata={"min": 2})
    """path-tracer maximum path depth (Mitsuba's max_depth; 2 = direct light only, 3 = one
    indirect bounce)"""
    rr_depth: int = field(default=3, metadata={"min": 1})
    """path depth from which Russian roulette starts"""
    floor_size: float = field(default=3.0, metadata={"min": 0.1})
    """side of the square floor in metres"""
    floor_texture_size: int = field(default=512, metadata={"min": 16})
    """resolution of the procedural floor texture (square, tiled patterns are baked into it)"""
    env_texture_width: int = field(default=128, metadata={"min": 8})
    """width of the lat-long environment map (height = width / 2)"""
    lights: tuple[int, int] = (1, 2)
    """[min, max] number of point lights"""
    light_temperature: tuple[float, float] = (2500.0, 9000.0)
    """[min, max] colour temperature of the point lights and the sky tint (kelvin)"""
    light_height: tuple[float, float] = (0.8, 2.5)
    """[min, max] height of the point lights above the floor (metres)"""
    light_to_env: tuple[float, float] = (0.3, 4.0)
    """[min, max] ratio of the point lights' irradiance at the objects to the environment's"""
    exposure: tuple[float, float] = (0.55, 0.85)
    """[min, max] target value of the 95th percentile of the exposed luminance (auto exposure)"""
    roughness: tuple[float, float] = (0.25, 0.9)
    """[min, max] roughness of objects, distractors and floor"""
    variant: str = field(default="llvm_ad_rgb", metadata={"choices": ("llvm_ad_rgb", "cuda_ad_rgb")})
    """Mitsuba variant"""

    def validate(self) -> None:
        _check_range("render.lights", self.lights, 0, 8)
        _check_range("render.light_temperature", self.light_temperature, 1000.0, 40000.0)
        _check_range("render.light_height", self.light_height, 0.05)
        _check_range("render.light_to_env", self.light_to_env, 0.0)
        _check_range("render.exposure", self.exposure, 0.01, 1.0)
        _check_range("render.roughness", self.roughness, 0.0, 1.0)


@dataclass
class PbrConfig:
    num_images: int = field(default=2000, metadata={"min": 0})
    """number of train_pbr images (scenes of images_per_scene images)"""
    images_per_scene: int = field(default=1000, metadata={"min": 1})
    """images per train_pbr scene (as BOP's PBR sets)"""
    targets: tuple[int, int] = (3, 8)
    """[min, max] target objects per image (capped at the number of objects)"""
    distractors: tuple[int, int] = (2, 6)
    """[min, max] distractor primitives per image"""
    elevation_deg: tuple[float, float] = (10.0, 85.0)
    """[min, max] camera elevation above the floor (degrees)"""
    roll_deg: tuple[float, float] = (-45.0, 45.0)
    """[min, max] in-plane camera roll (degrees)"""
    distance_scale: tuple[float, float] = (0.45, 1.0)
    """[min, max] camera distance as a multiple of the distance at which the targets' bounding
    sphere just fits in the image (< 1 truncates some objects)"""
    spread: float = field(default=1.6, metadata={"min": 0.5})
    """radius of the placement disc in median bounding radii times sqrt(number of objects)"""
    float_prob: float = field(default=0.2, metadata={"min": 0.0, "max": 1.0})
    """probability that an object floats above the floor (random orientation) instead of resting"""

    def validate(self) -> None:
        _check_range("train_pbr.targets", self.targets, 1)
        _check_range("train_pbr.distractors", self.distractors, 0)
        _check_range("train_pbr.elevation_deg", self.elevation_deg, 1.0, 89.0)
        _check_range("train_pbr.roll_deg", self.roll_deg, -180.0, 180.0)
        _check_range("train_pbr.distance_scale", self.distance_scale, 0.1)


@dataclass
class TestConfig:
    lm_images: int = field(default=100, metadata={"min": 0})
    """images of the LM-like test scene (000001); 0 skips it"""
    lmo_images: int = field(default=100, metadata={"min": 0})
    """images of the LM-O-like test scene (000002); 0 skips it"""
    min_target_visib: float = field(default=0.1, metadata={"min": 0.0, "max": 1.0})
    """instances below this visib_fract are not test targets (BOP: 0.1)"""
    lm_others: tuple[int, int] = (2, 5)
    """lm: [min, max] other target objects around the main one"""
    lm_distractors: tuple[int, int] = (1, 3)
    """lm: [min, max] distractors"""
    lm_min_visib: float = field(default=0.9, metadata={"min": 0.0, "max": 1.0})
    """lm: minimum visib_fract of the main target (little occlusion)"""
    lm_object_size: tuple[float, float] = (0.25, 0.45)
    """lm: [min, max] main-object diameter as a fraction of the image height"""
    lm_elevation_deg: tuple[float, float] = (15.0, 75.0)
    """lm: [min, max] camera elevation (degrees)"""
    lmo_targets: tuple[int, int] = (5, 8)
    """lmo: [min, max] target objects (capped at the number of objects)"""
    lmo_distractors: tuple[int, int] = (3, 6)
    """lmo: [min, max] distractors, placed mostly between the camera and the targets"""
    lmo_elevation_deg: tuple[float, float] = (8.0, 40.0)
    """lmo: [min, max] camera elevation (degrees)"""
    lmo_max_mean_visib: float = field(default=0.75, metadata={"min": 0.0, "max": 1.0})
    """lmo: layouts are redrawn (up to max_tries) until the mean visib_fract of the targets is
    at most this"""
    roll_deg: tuple[float, float] = (-15.0, 15.0)
    """[min, max] in-plane camera roll of the test images (degrees)"""

    def validate(self) -> None:
        _check_range("test.lm_others", self.lm_others, 0)
        _check_range("test.lm_distractors", self.lm_distractors, 0)
        _check_range("test.lm_object_size", self.lm_object_size, 0.01, 2.0)
        _check_range("test.lm_elevation_deg", self.lm_elevation_deg, 1.0, 89.0)
        _check_range("test.lmo_targets", self.lmo_targets, 1)
        _check_range("test.lmo_distractors", self.lmo_distractors, 0)
        _check_range("test.lmo_elevation_deg", self.lmo_elevation_deg, 1.0, 89.0)
        _check_range("test.roll_deg", self.roll_deg, -180.0, 180.0)


@dataclass
class SynthConfig:
    out_dir: str = "data/synth"
    """output dataset folder (BOP layout); an existing one is resumed"""
    seed: int = field(default=0, metadata={"min": 0})
    """global seed (per-image seeds derive from it, see the module docstring)"""
    objects: str = "procedural"
    """object source: 'procedural', 'ycbv' (meshes from ycbv_dir) or 'models_dir:/path' (BOP models)"""
    objects_seed: int = field(default=0, metadata={"min": 0})
    """seed of the procedural objects (objects: procedural)"""
    ycbv_dir: str = "../shared/data/ycbv_models"
    """folder of the YCB-V meshes (objects: ycbv)"""
    obj_ids: list[int] = field(default_factory=list)
    """subset of object ids to use (empty: all)"""
    splits: list[str] = field(default_factory=lambda: ["train_pbr", "test"])
    """splits to generate: train_pbr and/or test"""
    depth_scale: float = field(default=0.1, metadata={"choices": (0.1, 1.0)})
    """BOP depth_scale: depth PNG value = z_mm / depth_scale (0.1: 0.1 mm steps up to 6.5 m)"""
    camera: CameraConfig = field(default_factory=CameraConfig)
    """camera intrinsics and image size"""
    render: RenderConfig = field(default_factory=RenderConfig)
    """path tracer, lights and materials"""
    train_pbr: PbrConfig = field(default_factory=PbrConfig)
    """train_pbr split"""
    test: TestConfig = field(default_factory=TestConfig)
    """test split (scene 1: lm, scene 2: lmo)"""
    distractor_bank: int = field(default=12, metadata={"min": 1})
    """number of distinct distractor primitives (fixed per dataset, drawn from seed)"""
    distractor_size: tuple[float, float] = (0.3, 1.0)
    """[min, max] distractor size as a fraction of the median object diameter"""
    stable_pose_prob: float = field(default=0.8, metadata={"min": 0.0, "max": 1.0})
    """probability that a resting object uses one of its stable poses (else a random orientation)"""
    max_tries: int = field(default=20, metadata={"min": 1})
    """layout redraws per image when a mode's constraint (lm, lmo) is not met"""
    flush_every: int = field(default=25, metadata={"min": 1})
    """rewrite the scene JSON files every this many images (and at the end of a scene)"""
    contact_sheet_images: int = field(default=12, metadata={"min": 0})
    """images in <out>/<split>_contact_sheet.png (0: none)"""

    def validate(self) -> None:
        src = self.objects
        if not (src in ("procedural", "ycbv") or src.startswith("models_dir:")):
            raise ValueError(f"key 'objects': expected 'procedural', 'ycbv' or 'models_dir:/path', "
                             f"got {src!r}")
        if src.startswith("models_dir:") and not src[len("models_dir:"):].strip():
            raise ValueError("key 'objects': 'models_dir:' needs a folder, e.g. models_dir:/data/lm/models")
        for s in self.splits:
            if s not in ("train_pbr", "test"):
                raise ValueError(f"key 'splits': unknown split {s!r} (expected train_pbr, test)")
        _check_range("distractor_size", self.distractor_size, 0.01)


#: keys that may change between a run and its resumption (everything else must match)
_RESUMABLE_KEYS = ("out_dir", "splits", "train_pbr.num_images", "test.lm_images",
                   "test.lmo_images", "flush_every", "contact_sheet_images")


def _fingerprint(cfg: SynthConfig) -> dict:
    d = to_dict(cfg)
    for k in _RESUMABLE_KEYS:
        node = d
        parts = k.split(".")
        for p in parts[:-1]:
            node = node[p]
        node.pop(parts[-1], None)
    return d


def _diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def image_seed(seed: int, split: str, scene_id: int, im_id: int) -> int:
    """The 64-bit seed of one image: ``SeedSequence([seed, crc32(split), scene_id, im_id])``."""
    ss = np.random.SeedSequence([int(seed), zlib.crc32(split.encode()), int(scene_id), int(im_id)])
    a, b = ss.generate_state(2, np.uint32)
    return (int(a) << 32) | int(b)


# ----------------------------------------------------------------------------------------------
# objects
# ----------------------------------------------------------------------------------------------

def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _linear_to_srgb(c: np.ndarray) -> np.ndarray:
    c = np.clip(np.asarray(c, np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)


@dataclass
class SynthObject:
    """One target object as the renderers need it (metres, object frame)."""

    obj_id: int
    name: str
    mesh: trimesh.Trimesh
    colors: np.ndarray | None = None
    """(N, 3) float32 linear albedo per vertex (None: texture or grey)"""
    uv: np.ndarray | None = None
    """(N, 2) texture coordinates (Mitsuba convention: v = 0 is the top row of the texture)"""
    texture: np.ndarray | None = None
    """(H, W, 3) float32 linear texture"""
    smooth: bool = True
    """smooth shading (vertex normals) or flat"""
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """bounding-sphere centre (bbox centre, object frame)"""
    radius: float = 0.0
    """bounding-sphere radius"""
    hull: np.ndarray | None = None
    """(M, 3) convex-hull vertices (lowest-point computations)"""
    stable: tuple[np.ndarray, np.ndarray] | None = None
    """(transforms (P, 4, 4), probabilities (P,)) of resting poses on z = 0, if computed"""


def _albedo(c: np.ndarray) -> np.ndarray:
    """sRGB uint8/float colours -> linear albedo clipped to [0.02, 0.9] (no perfect black/white)."""
    c = np.asarray(c)
    c = c[:, :3].astype(np.float64) / (255.0 if c.dtype == np.uint8 or c.max() > 1.0 else 1.0)
    return np.clip(_srgb_to_linear(c), 0.02, 0.9).astype(np.float32)


def _is_smooth(mesh: trimesh.Trimesh) -> bool:
    """Flat shading for meshes with sharp edges that share vertices (a box of 8 vertices)."""
    try:
        fn = mesh.face_normals
        vn = mesh.vertex_normals
        dev = np.einsum("fi,fki->fk", fn, vn[mesh.faces])  # cos between face and its vertices
        return float((dev < math.cos(math.radians(40))).mean()) < 0.02
    except Exception:  # pragma: no cover - degenerate meshes
        return True


def _prepare(obj_id: int, name: str, mesh: trimesh.Trimesh, texture: np.ndarray | None = None,
             uv: np.ndarray | None = None, colors: np.ndarray | None = None) -> SynthObject:
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise SynthError(f"object {obj_id} ({name}): expected a triangle mesh with faces")
    if colors is None and texture is None:
        vis = mesh.visual
        if getattr(vis, "kind", None) == "texture" and getattr(vis, "uv", None) is not None \
                and getattr(getattr(vis, "material", None), "image", None) is not None:
            img = np.asarray(vis.material.image.convert("RGB"))
            texture = _srgb_to_linear(img / 255.0).astype(np.float32)
            uv = np.asarray(vis.uv, np.float64)
        elif getattr(vis, "kind", None) in ("vertex", "face"):  # face colours -> per vertex
            colors = _albedo(np.asarray(vis.vertex_colors))
    if texture is not None:
        if uv is None or len(uv) != len(mesh.vertices):
            raise SynthError(f"object {obj_id} ({name}): a texture needs one uv per vertex")
        uv = np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1)  # OBJ/PLY v = 0 at the bottom -> Mitsuba top
        uv = np.mod(uv, 1.0) if (uv.min() < 0 or uv.max() > 1) else uv
    if colors is None and texture is None:
        colors = np.full((len(mesh.vertices), 3), 0.45, np.float32)
    v = np.asarray(mesh.vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    center = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(v - center, axis=1).max())
    try:
        hull = np.asarray(mesh.convex_hull.vertices, np.float64)
    except Exception:  # scipy missing or a degenerate hull: the lowest vertex is the same
        hull = v
    stable = None
    try:
        T, p = trimesh.poses.compute_stable_poses(mesh, sigma=0.0, n_samples=1)
        if len(T):
            keep = p > 1e-3
            T, p = np.asarray(T)[keep], np.asarray(p)[keep]
            stable = (T, p / p.sum()) if len(T) else None
    except Exception:  # scipy not installed: resting objects use random orientations
        stable = None
    return SynthObject(obj_id, name, mesh, colors, uv, texture, _is_smooth(mesh), center, radius,
                       hull, stable)


def _read_models_dir(folder: Path) -> dict[int, tuple[str, trimesh.Trimesh, np.ndarray | None,
                                                      np.ndarray | None, np.ndarray | None]]:
    info_path = folder / "models_info.json"
    infos = bop.load_models_info(info_path)  # BopError names the file
    out = {}
    for oid in infos:
        path = folder / f"obj_{oid:06d}.ply"
        ply = bop.read_ply(path)
        if len(ply["faces"]) == 0:
            raise SynthError(f"{path}: the model has no faces (a mesh is needed to render it)")
        mesh = trimesh.Trimesh(ply["pts"], ply["faces"], process=False)
        tex, uv, col = None, None, None
        if ply["texture_file"] and ply["texcoords"] is not None:
            tpath = folder / ply["texture_file"]
            img = cv2.imread(str(tpath), cv2.IMREAD_COLOR)
            if img is None:
                raise SynthError(f"{path}: texture file {tpath} cannot be read")
            tex = _srgb_to_linear(cv2.cvtColor(img, cv2.COLOR_BGR2RGB) / 255.0).astype(np.float32)
            uv = ply["texcoords"]
        elif ply["colors"] is not None:
            col = _albedo(ply["colors"])
        out[oid] = (f"obj_{oid:06d}", mesh, tex, uv, col)
    return out


def load_objects(cfg: SynthConfig, dataset_root: str | os.PathLike | None = None
                 ) -> dict[int, SynthObject]:
    """The target objects of ``cfg.objects``; with ``dataset_root`` also writes the BOP models
    folder ``<dataset_root>/models`` (``obj_XXXXXX.ply`` in mm + ``models_info.json``)."""
    models_out = None if dataset_root is None else Path(bop.models_dir(dataset_root))
    src = cfg.objects
    raw: dict[int, tuple] = {}
    export: Callable[[], None] | None = None
    if src == "procedural":
        from mrpe_dr.synth.procedural import export_models, procedural_objects

        objs = procedural_objects(cfg.objects_seed)
        objs = _subset(objs, cfg.obj_ids, src)
        raw = {oid: (o.name, o.mesh, None, None, None) for oid, o in objs.items()}
        if models_out is not None:
            export = lambda: export_models(objs, dataset_root)  # noqa: E731
    elif src == "ycbv":
        from mrpe_dr.synth import mesh_import

        folder = Path(cfg.ycbv_dir)
        if not folder.is_dir():
            raise SynthError(f"key 'ycbv_dir': {folder} is not a folder (objects: ycbv needs the "
                             f"YCB-V meshes)")
        specs = mesh_import.ycbv_specs(folder)
        if cfg.obj_ids:
            missing = sorted(set(cfg.obj_ids) - {int(s.obj_id) for s in specs})
            if missing:
                raise SynthError(f"key 'obj_ids': {missing} are not YCB-V objects of {folder}")
            specs = [s for s in specs if int(s.obj_id) in set(cfg.obj_ids)]
        raw = {int(s.obj_id): (Path(s.path).parent.name, mesh_import.load_mesh(s), None, None, None)
               for s in specs}
        if models_out is not None:
            export = lambda: mesh_import.import_meshes(specs, dataset_root)  # noqa: E731
    else:
        folder = Path(src[len("models_dir:"):].strip())
        if not folder.is_dir():
            raise SynthError(f"key 'objects': {folder} is not a folder (objects: models_dir:PATH "
                             f"expects a BOP models folder with models_info.json)")
        raw = _subset(_read_models_dir(folder), cfg.obj_ids, src)

        def export() -> None:
            out = Path(models_out)
            if out.resolve() == folder.resolve():
                return
            out.mkdir(parents=True, exist_ok=True)
            infos = bop.load_models_info(folder / "models_info.json")
            for oid in raw:
                ply = folder / f"obj_{oid:06d}.ply"
                _atomic_copy(ply, out / ply.name)
                tf = bop.read_ply(ply)["texture_file"]
                if tf and (folder / tf).is_file():
                    _atomic_copy(folder / tf, out / Path(tf).name)
            bop.save_models_info(out / "models_info.json", {k: infos[k] for k in raw})
    if not raw:
        raise SynthError(f"key 'objects': {src} gave no objects")
    out = {int(oid): _prepare(int(oid), name, mesh, tex, uv, col)
           for oid, (name, mesh, tex, uv, col) in sorted(raw.items())}
    if export is not None and models_out is not None:
        export()
    return out


def _check_source(cfg: SynthConfig) -> None:
    """Fail early (naming the key) when the object source folder is missing."""
    if cfg.objects == "ycbv" and not Path(cfg.ycbv_dir).is_dir():
        raise SynthError(f"key 'ycbv_dir': {cfg.ycbv_dir} is not a folder (objects: ycbv needs the "
                         f"YCB-V meshes)")
    if cfg.objects.startswith("models_dir:"):
        folder = Path(cfg.objects[len("models_dir:"):].strip())
        if not (folder / "models_info.json").is_file():
            raise SynthError(f"key 'objects': {folder} is not a folder with models_info.json "
                             f"(objects: models_dir:PATH expects a BOP models folder)")


def _subset(objs: dict, ids: list[int], src: str) -> dict:
    if not ids:
        return dict(objs)
    missing = sorted(set(ids) - set(objs))
    if missing:
        raise SynthError(f"key 'obj_ids': {missing} not among the objects of {src} "
                         f"({sorted(objs)})")
    return {k: objs[k] for k in sorted(set(ids))}


def _save_json(path: str | os.PathLike, content: Any) -> None:
    """Atomic JSON write (temporary file in the same folder, fsync, ``os.replace``) in
    bop_toolkit's layout (one sorted top-level entry per line)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(content, dict):
        items = sorted(content.items(), key=lambda kv: kv[0])
        body = ",\n".join(f"  {json.dumps(str(k))}: {json.dumps(v, sort_keys=True)}"
                           for k, v in items)
        text = "{\n" + body + ("\n" if items else "") + "}\n"
    else:
        text = json.dumps(content, sort_keys=True, indent=1) + "\n"
    tmp = path.with_name("." + path.name + f".{os.getpid()}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _atomic_copy(src: Path, dst: Path) -> None:
    tmp = dst.with_name("." + dst.name + f".{os.getpid()}.tmp")
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


# ----------------------------------------------------------------------------------------------
# distractors, floor
# ----------------------------------------------------------------------------------------------

def make_distractor_bank(seed: int, n: int, size_range_m: tuple[float, float]
                         ) -> list[trimesh.Trimesh]:
    """``n`` random primitives (box, sphere, cylinder, cone, capsule, torus) with sizes (largest
    extent) in ``size_range_m`` metres, drawn from ``seed``; centred at their bbox centre."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(b"distractors")]))
    bank = []
    for _ in range(n):
        kind = rng.choice(["box", "sphere", "cylinder", "cone", "capsule", "torus"])
        s = rng.uniform(*size_range_m)
        a = rng.uniform(0.3, 1.0, 3)
        a = a / a.max() * s
        if kind == "box":
            m = trimesh.creation.box(extents=a)
        elif kind == "sphere":
            m = trimesh.creation.icosphere(subdivisions=2, radius=0.5 * s)
            m.apply_scale([1.0, a[1] / s * 0.5 + 0.5, a[2] / s * 0.5 + 0.5])
        elif kind == "cylinder":
            m = trimesh.creation.cylinder(radius=0.5 * a[0], height=a[2], sections=24)
        elif kind == "cone":
            m = trimesh.creation.cone(radius=0.5 * a[0], height=a[2], sections=24)
        elif kind == "capsule":
            m = trimesh.creation.capsule(height=max(a[2] - a[0], 1e-3), radius=0.5 * a[0],
                                         count=[12, 12])
        else:
            R = 0.5 * s
            m = trimesh.creation.torus(major_radius=R * 0.7, minor_radius=R * rng.uniform(0.12, 0.3),
                                       major_sections=24, minor_sections=12)
        v = np.asarray(m.vertices)
        m.apply_translation(-0.5 * (v.min(0) + v.max(0)))
        bank.append(trimesh.Trimesh(m.vertices, m.faces, process=False))
    return bank


def floor_mesh(size: float) -> trimesh.Trimesh:
    """The floor: a size x size square at z = 0 (world frame), normal +z, 2 triangles."""
    h = 0.5 * size
    v = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    return trimesh.Trimesh(v, np.array([[0, 1, 2], [0, 2, 3]]), process=False)


# ----------------------------------------------------------------------------------------------
# procedural textures and lights (numpy)
# ----------------------------------------------------------------------------------------------

def _noise(rng: np.random.Generator, h: int, w: int, cells: float, octaves: int = 4,
           persistence: float = 0.5) -> np.ndarray:
    """Value noise in [0, 1]: bicubic upsampled random grids, octaves summed."""
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        c = max(2, int(round(cells * 2 ** o)))
        g = rng.random((c + 1, c + 1)).astype(np.float32)
        out += amp * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= persistence
    out /= total
    lo, hi = out.min(), out.max()
    return (out - lo) / max(hi - lo, 1e-6)


def _random_color(rng: np.random.Generator, sat: tuple[float, float] = (0.0, 0.9),
                  val: tuple[float, float] = (0.1, 0.95)) -> np.ndarray:
    """Linear RGB of a random HSV colour."""
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(*sat) * 255, rng.uniform(*val) * 255]]],
                   np.float32)
    rgb = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0] / 255.0
    return _srgb_to_linear(rgb)


def floor_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Random procedural floor texture (size, size, 3) float32 linear albedo: checker, stripes,
    tiles, noise blends or wood-like rings, with a noise modulation."""
    kind = rng.integers(0, 5)
    c1, c2 = _random_color(rng), _random_color(rng)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    ang = rng.uniform(0, np.pi)
    u = xx * np.cos(ang) + yy * np.sin(ang)
    v = -xx * np.sin(ang) + yy * np.cos(ang)
    if kind == 0:  # checker
        n = rng.integers(4, 40)
        a = ((np.floor(u * n) + np.floor(v * n)) % 2).astype(np.float32)
    elif kind == 1:  # stripes
        n = rng.integers(4, 60)
        a = (0.5 + 0.5 * np.sin(2 * np.pi * n * u)).astype(np.float32)
        a = (a > rng.uniform(0.2, 0.8)).astype(np.float32) if rng.random() < 0.5 else a
    elif kind == 2:  # tiles with grout
        n = rng.integers(3, 20)
        fu, fv = (u * n) % 1.0, (v * n) % 1.0
        g = rng.uniform(0.02, 0.08)
        a = ((fu < g) | (fv < g)).astype(np.float32)
    elif kind == 3:  # noise blend
        a = _noise(rng, size, size, rng.uniform(2, 12), octaves=5)
    else:  # rings (wood-like)
        cx, cy = rng.uniform(-1, 2, 2)
        r = np.sqrt((xx - cx) ** 2 + (yy - cy) ** 2)
        a = (0.5 + 0.5 * np.sin(2 * np.pi * rng.uniform(10, 60) * r
                                + 6 * _noise(rng, size, size, 4, 3))).astype(np.float32)
    tex = c1[None, None, :] * (1 - a[..., None]) + c2[None, None, :] * a[..., None]
    mod = 1.0 + rng.uniform(0.0, 0.5) * (_noise(rng, size, size, rng.uniform(3, 16), 4) - 0.5)
    return np.clip(tex * mod[..., None], 0.01, 0.9).astype(np.float32)


def env_texture(rng: np.random.Generator, width: int, tint: np.ndarray) -> np.ndarray:
    """Random lat-long environment (width/2, width, 3) float32 linear radiance (mean ~1): a
    sky-to-ground gradient tinted by ``tint`` with noise blotches (the visible background)."""
    h = max(4, width // 2)
    theta = (np.arange(h, dtype=np.float32) + 0.5) / h  # 0 = up (+y of the envmap), 1 = down
    sky = tint * rng.uniform(0.7, 1.3, 3) * _srgb_to_linear(np.full(3, rng.uniform(0.5, 1.0)))
    horizon = _random_color(rng, (0.0, 0.4), (0.5, 1.0))
    ground = _random_color(rng, (0.0, 0.7), (0.1, 0.6))
    t_up = np.clip(theta / 0.5, 0, 1)[:, None]
    t_dn = np.clip((theta - 0.5) / 0.5, 0, 1)[:, None]
    col = np.where((theta < 0.5)[:, None], sky * (1 - t_up) + horizon * t_up,
                   horizon * (1 - t_dn) + ground * t_dn)
    img = np.repeat(col[:, None, :], width, axis=1).astype(np.float32)
    blot = _noise(rng, h, width, rng.uniform(3, 10), 4)
    blot_col = _random_color(rng, (0.2, 1.0), (0.3, 1.0))
    k = rng.uniform(0.0, 0.8)
    img = img * (1 - k * blot[..., None]) + k * blot[..., None] * blot_col
    return (img / max(float(img.mean()), 1e-3)).astype(np.float32)


def blackbody_rgb(kelvin: float) -> np.ndarray:
    """Linear RGB (max component 1) of a black body at ``kelvin`` (Tanner Helland's fit of the
    CIE colour of Planckian light, converted from sRGB)."""
    t = kelvin / 100.0
    if t <= 66:
        r = 255.0
        g = 99.4708025861 * math.log(t) - 161.1195681661
        b = 0.0 if t <= 19 else 138.5177312231 * math.log(t - 10) - 305.0447927307
    else:
        r = 329.698727446 * (t - 60) ** -0.1332047592
        g = 288.1221695283 * (t - 60) ** -0.0755148492
        b = 255.0
    c = _srgb_to_linear(np.clip([r, g, b], 0, 255) / 255.0)
    return (c / c.max()).astype(np.float64)


# ----------------------------------------------------------------------------------------------
# layouts
# ----------------------------------------------------------------------------------------------

@dataclass
class Placed:
    """An object or distractor placed in the world (floor) frame: x_world = R x_obj + t."""

    key: int
    """obj_id for targets, bank index for distractors"""
    R: np.ndarray
    t: np.ndarray
    center: np.ndarray
    """bounding-sphere centre in the world frame"""
    radius: float
    color: np.ndarray | None = None
    """distractor base colour (linear)"""
    roughness: float = 0.5
    specular: float = 0.5
    metallic: float = 0.0


@dataclass
class Layout:
    """Everything that defines one image (numpy only; the renderers consume it). The geometry is
    drawn first (:meth:`SceneSampler.sample`); the appearance fields stay None until
    :meth:`SceneSampler.environment` fills them for the accepted geometry."""

    mode: str
    R_cw: np.ndarray
    """world -> camera rotation"""
    t_cw: np.ndarray
    """world -> camera translation (metres)"""
    targets: list[Placed]
    distractors: list[Placed]
    focus: np.ndarray
    """the point the camera looks at (world)"""
    main: int = -1
    """index of the main target (lm mode)"""
    use_floor: bool = True
    floor_tex: np.ndarray | None = None
    floor_roughness: float = 0.5
    env_tex: np.ndarray | None = None
    env_scale: float = 1.0
    lights: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    """(position in world (3,), RGB intensity (3,)) per point light"""
    exposure: float = 0.7

    def target_pose(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """GT pose of target i: (R_m2c, t_m2c)."""
        p = self.targets[i]
        return self.R_cw @ p.R, self.R_cw @ p.t + self.t_cw


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, roll: float) -> tuple[np.ndarray, np.ndarray]:
    """World -> OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target`` with
    world z up and an in-plane roll (radians). Returns (R_cw, t_cw)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    R = np.stack([x, y, z])
    return R, -R @ eye


class SceneSampler:
    """Draws :class:`Layout` s for the modes ``pbr``, ``lm`` and ``lmo`` from a numpy Generator.

    Args:
        objects: the target objects; bank: the distractor primitives; cfg: the generator config.
    """

    def __init__(self, objects: dict[int, SynthObject], bank: list[trimesh.Trimesh],
                 cfg: SynthConfig):
        self.objects = objects
        self.cfg = cfg
        self.ids = sorted(objects)
        self.bank_center = [np.zeros(3) for _ in bank]
        self.bank_radius = [float(np.linalg.norm(np.asarray(m.vertices), axis=1).max()) for m in bank]
        self.bank_hull = [np.asarray(m.vertices, np.float64) for m in bank]
        self.r_med = float(np.median([o.radius for o in objects.values()]))
        K = cfg.camera.K()
        W, H = cfg.camera.width, cfg.camera.height
        half = [math.atan(min(K[0, 2], W - K[0, 2]) / K[0, 0]),
                math.atan(min(K[1, 2], H - K[1, 2]) / K[1, 1])]
        self.half_fov = min(half)
        self.K, self.W, self.H = K, W, H

    # -- single objects ---------------------------------------------------------------------------
    def _orient(self, rng, hull: np.ndarray, stable, floating: bool) -> tuple[np.ndarray, float]:
        """Rotation object -> world and the height of the object origin so that its lowest point
        touches the floor (plus a random lift when floating)."""
        if not floating and stable is not None and rng.random() < self.cfg.stable_pose_prob:
            T, p = stable
            k = rng.choice(len(p), p=p)
            R = _rot_z(rng.uniform(0, 2 * np.pi)) @ T[k][:3, :3]
        else:
            R = _random_rotation(rng)
        z_min = float((hull @ R.T)[:, 2].min())
        lift = rng.uniform(0.02, 1.5) * self.r_med if floating else 0.0
        return R, -z_min + lift

    def _make(self, rng, key: int, is_target: bool, float_prob: float) -> Placed:
        if is_target:
            o = self.objects[key]
            hull, stable, c, r = o.hull, o.stable, o.center, o.radius
        else:
            hull, stable, c, r = self.bank_hull[key], None, self.bank_center[key], self.bank_radius[key]
        floating = rng.random() < float_prob
        R, tz = self._orient(rng, hull, stable, floating)
        p = Placed(key, R, np.array([0.0, 0.0, tz]), R @ c + np.array([0.0, 0.0, tz]), r)
        lo, hi = self.cfg.render.roughness
        p.roughness = float(rng.uniform(lo, hi))
        p.specular = float(rng.uniform(0.2, 0.7))
        p.metallic = float(rng.uniform(0.0, 0.6)) if rng.random() < 0.1 else 0.0
        if not is_target:
            p.color = _random_color(rng, (0.0, 1.0), (0.15, 0.95))
        return p

    @staticmethod
    def _move(p: Placed, xy: np.ndarray) -> None:
        d = np.array([xy[0], xy[1], 0.0]) - np.array([p.center[0], p.center[1], 0.0])
        p.t = p.t + d
        p.center = p.center + d

    @staticmethod
    def _free(p: Placed, placed: list[Placed], gap: float) -> bool:
        return all(np.linalg.norm(p.center - q.center) >= (p.radius + q.radius) * (1 + gap)
                   for q in placed)

    def _place_in(self, rng, items: list[Placed], placed: list[Placed], sampler_xy,
                  gap: float = 0.02, tries: int = 200) -> list[Placed]:
        """Place ``items`` one by one at positions from ``sampler_xy(scale)`` without overlap with
        ``placed`` (rejection; the region grows by 5% after each 25 failures)."""
        out = []
        for p in items:
            scale = 1.0
            for k in range(tries):
                self._move(p, sampler_xy(scale))
                if self._free(p, placed + out, gap):
                    out.append(p)
                    break
                if k % 25 == 24:
                    scale *= 1.05
            # an object that never fits is dropped (rare: only for very crowded configs)
        return out

    @staticmethod
    def _disc(rng, radius: float, center=(0.0, 0.0)):
        def f(scale: float) -> np.ndarray:
            r = radius * scale * math.sqrt(rng.random())
            a = rng.uniform(0, 2 * np.pi)
            return np.array([center[0] + r * math.cos(a), center[1] + r * math.sin(a)])
        return f

    # -- environment ------------------------------------------------------------------------------
    def environment(self, rng: np.random.Generator, L: Layout) -> Layout:
        """Fill the appearance of ``L`` (floor texture, environment, lights, exposure) in place."""
        rc = self.cfg.render
        focus = L.focus
        kelvin = rng.uniform(*rc.light_temperature)
        tint = blackbody_rgb(rng.uniform(*rc.light_temperature))
        env = env_texture(rng, rc.env_texture_width, tint)
        env_scale = float(rng.uniform(0.3, 1.2))
        lights = []
        n_l = int(rng.integers(rc.lights[0], rc.lights[1] + 1))
        for _ in range(n_l):
            h = rng.uniform(*rc.light_height)
            a = rng.uniform(0, 2 * np.pi)
            rad = rng.uniform(0.0, 1.2) * h
            pos = focus + np.array([rad * math.cos(a), rad * math.sin(a), h])
            d2 = float(np.sum((pos - focus) ** 2))
            # irradiance at the focus = I / d^2; the environment gives ~pi * env_scale (mean 1)
            ratio = rng.uniform(*rc.light_to_env) / max(n_l, 1)
            power = ratio * math.pi * env_scale * d2
            col = blackbody_rgb(rng.uniform(*rc.light_temperature)) if rng.random() < 0.8 \
                else blackbody_rgb(kelvin)
            lights.append((pos, col / max(float(col @ [0.2126, 0.7152, 0.0722]), 1e-3) * power))
        L.floor_tex = floor_texture(rng, rc.floor_texture_size)
        L.floor_roughness = float(rng.uniform(*rc.roughness))
        L.env_tex, L.env_scale, L.lights = env, env_scale, lights
        L.exposure = float(rng.uniform(*rc.exposure))
        return L

    def _camera(self, rng, focus, dist, elev_deg, roll_deg, azimuth=None):
        e = math.radians(rng.uniform(*elev_deg))
        a = rng.uniform(0, 2 * np.pi) if azimuth is None else azimuth
        eye = focus + dist * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a),
                                       math.sin(e)])
        return look_at(eye, focus, math.radians(rng.uniform(*roll_deg))), eye

    @staticmethod
    def _drop_near_camera(eye, items: list[Placed], margin: float) -> list[Placed]:
        return [p for p in items if np.linalg.norm(p.center - eye) > p.radius + margin]

    def _fit_distance(self, focus, targets: list[Placed]) -> float:
        rho = max(np.linalg.norm(p.center - focus) + p.radius for p in targets)
        return rho / math.sin(self.half_fov)

    # -- modes ------------------------------------------------------------------------------------
    def sample(self, rng: np.random.Generator, mode: str, im_id: int = 0) -> Layout:
        """One layout of ``mode`` (``pbr``, ``lm`` or ``lmo``); ``im_id`` picks lm's main object."""
        if mode == "pbr":
            return self._pbr(rng)
        if mode == "lm":
            return self._lm(rng, im_id)
        if mode == "lmo":
            return self._lmo(rng)
        raise ValueError(f"unknown mode {mode!r}")

    def _pbr(self, rng) -> Layout:
        c = self.cfg.train_pbr
        n_t = min(int(rng.integers(c.targets[0], c.targets[1] + 1)), len(self.ids))
        ids = [int(i) for i in rng.choice(self.ids, n_t, replace=False)]
        n_d = min(int(rng.integers(c.distractors[0], c.distractors[1] + 1)), len(self.bank_radius))
        dis = [int(i) for i in rng.choice(len(self.bank_radius), n_d, replace=False)] if n_d else []
        items = [self._make(rng, i, True, c.float_prob) for i in ids]
        ditems = [self._make(rng, i, False, c.float_prob) for i in dis]
        area = c.spread * self.r_med * math.sqrt(len(items) + len(ditems))
        disc = self._disc(rng, area)
        targets = self._place_in(rng, items, [], disc)  # the first one always fits
        distract = self._place_in(rng, ditems, targets, disc)
        cen = np.mean([p.center for p in targets], axis=0)
        focus = cen + np.array([*rng.normal(0, 0.15 * area, 2), 0.0])
        dist = self._fit_distance(focus, targets) * rng.uniform(*c.distance_scale)
        dist = max(dist, 4 * self.r_med)
        (R, t), eye = self._camera(rng, focus, dist, c.elevation_deg, c.roll_deg)
        targets = self._drop_near_camera(eye, targets, 0.05)
        distract = self._drop_near_camera(eye, distract, 0.05)
        return Layout("pbr", R, t, targets, distract, focus)

    def _lm(self, rng, im_id: int) -> Layout:
        c = self.cfg.test
        main_id = self.ids[im_id % len(self.ids)]
        main = self._make(rng, main_id, True, 0.0)
        self._move(main, np.zeros(2))
        others = [i for i in self.ids if i != main_id]
        n_o = min(int(rng.integers(c.lm_others[0], c.lm_others[1] + 1)), len(others))
        ids = [int(i) for i in rng.choice(others, n_o, replace=False)] if n_o else []
        n_d = min(int(rng.integers(c.lm_distractors[0], c.lm_distractors[1] + 1)),
                  len(self.bank_radius))
        dis = [int(i) for i in rng.choice(len(self.bank_radius), n_d, replace=False)] if n_d else []
        items = [self._make(rng, i, True, 0.1) for i in ids]
        ditems = [self._make(rng, i, False, 0.1) for i in dis]
        r_out = main.radius + 4.0 * self.r_med

        def ring(scale: float) -> np.ndarray:
            r = rng.uniform(main.radius + self.r_med, r_out * scale)
            a = rng.uniform(0, 2 * np.pi)
            return np.array([r * math.cos(a), r * math.sin(a)])

        placed = self._place_in(rng, items + ditems, [main], ring)
        targets = [main] + [p for p in placed if any(p is q for q in items)]
        distract = [p for p in placed if any(p is q for q in ditems)]
        focus = main.center + rng.normal(0, 0.05 * main.radius, 3)
        size = rng.uniform(*c.lm_object_size) * self.H
        dist = 2 * main.radius * self.K[1, 1] / size
        dist = max(dist, 2.5 * main.radius)
        (R, t), eye = self._camera(rng, focus, dist, c.lm_elevation_deg, c.roll_deg)
        keep_t = self._drop_near_camera(eye, targets[1:], 0.05)
        targets = [main] + keep_t
        distract = self._drop_near_camera(eye, distract, 0.05)
        return Layout("lm", R, t, targets, distract, focus, main=0)

    def _lmo(self, rng) -> Layout:
        c = self.cfg.test
        n_t = min(int(rng.integers(c.lmo_targets[0], c.lmo_targets[1] + 1)), len(self.ids))
        ids = [int(i) for i in rng.choice(self.ids, n_t, replace=False)]
        n_d = min(int(rng.integers(c.lmo_distractors[0], c.lmo_distractors[1] + 1)),
                  len(self.bank_radius))
        dis = [int(i) for i in rng.choice(len(self.bank_radius), n_d, replace=False)] if n_d else []
        items = [self._make(rng, i, True, 0.1) for i in ids]
        ditems = [self._make(rng, i, False, 0.1) for i in dis]
        area = 1.2 * self.r_med * math.sqrt(len(items))
        targets = self._place_in(rng, items, [], self._disc(rng, area), gap=0.0)
        cen = np.mean([p.center for p in targets], axis=0)
        azim = rng.uniform(0, 2 * np.pi)
        toward = np.array([math.cos(azim), math.sin(azim)])
        front = cen[:2] + toward * (area + 1.5 * self.r_med)

        def in_front(scale: float) -> np.ndarray:
            lateral = np.array([-toward[1], toward[0]]) * rng.uniform(-1, 1) * area * scale
            return front + toward * rng.uniform(-0.5, 1.5) * self.r_med * scale + lateral

        distract = self._place_in(rng, ditems, targets, in_front, gap=0.0)
        focus = cen.copy()
        dist = self._fit_distance(focus, targets) * rng.uniform(0.7, 1.1)
        dist = max(dist, 4 * self.r_med + area)
        (R, t), eye = self._camera(rng, focus, dist, c.lmo_elevation_deg, c.roll_deg, azim)
        targets = self._drop_near_camera(eye, targets, 0.05)
        distract = self._drop_near_camera(eye, distract, 0.05)
        return Layout("lmo", R, t, targets, distract, focus)


# ----------------------------------------------------------------------------------------------
# Mitsuba scene: path-traced RGB and full-scene depth
# ----------------------------------------------------------------------------------------------

_ENV_Y_UP_TO_Z_UP = np.array([[1.0, 0, 0, 0], [0, 0, -1.0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])
_PARKED = np.array([0.0, 0.0, -1.0e3])  # unused meshes: shrunk to a point behind the camera


def _parked_matrix() -> np.ndarray:
    M = np.diag([1e-4, 1e-4, 1e-4, 1.0])
    M[:3, 3] = _PARKED
    return M


class MitsubaScene:
    """One persistent Mitsuba scene (camera frame) re-posed for every image.

    Holds one mesh per target object (vertices re-posed per image), one instanced mesh (a
    ``shapegroup`` in its object frame + an ``instance``) per distractor of the bank, the floor
    (a 2-triangle mesh), an environment map and ``max_lights`` point lights. :meth:`set_geometry`
    puts the meshes at their camera-frame poses (unused ones are shrunk to a point far behind the
    camera, and left alone while they stay unused), :meth:`set_appearance` sets materials,
    textures and lights; :meth:`render_linear` path-traces, :meth:`raycast` gives camera z and the
    hit shape of every pixel-centre ray.

    Args:
        hide_env: hide the environment from camera rays (black background; tests).
    """

    def __init__(self, objects: dict[int, SynthObject], bank: list[trimesh.Trimesh],
                 floor: trimesh.Trimesh, K: np.ndarray, width: int, height: int,
                 rcfg: RenderConfig, hide_env: bool = False):
        from mrpe_dr.render import ensure_variant

        ensure_variant(rcfg.variant)
        import drjit as dr
        import mitsuba as mi

        from mrpe_dr.geometry.mitsuba_camera import camera_rays, opencv_to_pinhole_sensor

        self.dr, self.mi = dr, mi
        self.K, self.W, self.H = np.asarray(K, np.float64), int(width), int(height)
        self.rcfg = rcfg
        self.max_lights = max(1, rcfg.lights[1])
        # multi-jittered samples (any count; Mitsuba's stratified sampler wants squares)
        sensor = opencv_to_pinhole_sensor(self.K, np.eye(3), np.zeros(3), self.W, self.H,
                                          sampler={"type": "multijitter",
                                                   "sample_count": int(rcfg.spp), "jitter": True})
        d: dict[str, Any] = {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": int(rcfg.max_depth),
                           "rr_depth": int(rcfg.rr_depth), "hide_emitters": bool(hide_env)},
            "sensor": sensor,
        }
        self._rest: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
        self._meshes: dict[str, Any] = {}
        self._bsdf: dict[str, str] = {}
        self._inst: set[str] = set()
        self._parked: dict[str, bool] = {}
        for oid, o in objects.items():
            tex_bsdf = None
            if o.texture is not None:
                tex_bsdf = {"type": "bitmap", "bitmap": mi.Bitmap(o.texture), "raw": True,
                            "filter_type": "bilinear"}
            # plain meshes: Mitsuba 3.9 interpolates mesh attributes (vertex colours) wrongly on
            # instanced meshes, so only the uniformly coloured distractors are instanced
            d[f"obj_{oid}"] = self._mesh(f"obj_{oid}", o.mesh, o.smooth, o.colors, o.uv, tex_bsdf)
        for k, m in enumerate(bank):
            self._instanced(d, f"dis_{k}", m, _is_smooth(m), None, None, None)
        ft = np.full((rcfg.floor_texture_size, rcfg.floor_texture_size, 3), 0.5, np.float32)
        uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
        d["floor"] = self._mesh("floor", floor, False, None, uv,
                                {"type": "bitmap", "bitmap": mi.Bitmap(ft), "raw": True,
                                 "filter_type": "bilinear"})
        ew = rcfg.env_texture_width
        d["env"] = {"type": "envmap", "bitmap": mi.Bitmap(np.ones((max(4, ew // 2), ew, 3), np.float32)),
                    "to_world": mi.ScalarTransform4f(_ENV_Y_UP_TO_Z_UP.tolist())}
        for k in range(self.max_lights):
            d[f"light_{k}"] = {"type": "point", "position": _PARKED.tolist(),
                               "intensity": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
        self.scene = mi.load_dict(d)
        self.params = mi.traverse(self.scene)
        self.obj_keys = {oid: f"obj_{oid}" for oid in objects}
        self.bank_keys = [f"dis_{k}" for k in range(len(bank))]
        #: Dr.Jit registry id of each mesh (objects, distractors, floor): what :meth:`raycast`
        #: returns per pixel
        def rid(sh) -> int:
            return int(np.array(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(sh)))[0])

        by_id = {sh.id(): sh for sh in self.scene.shapes()}
        self.shape_of = {name: rid(by_id[f"inst_{name}"] if name in self._inst else m)
                         for name, m in self._meshes.items()}
        # pixel-centre rays of the camera (camera frame = scene frame)
        o, dirs, zper = camera_rays(self.K, np.eye(3), np.zeros(3), self.H, self.W, normalize=True)
        dn = dirs.reshape(-1, 3).numpy().astype(np.float32)
        self._rays = mi.Ray3f(mi.Point3f(0.0, 0.0, 0.0),
                              mi.Vector3f(dn[:, 0].copy(), dn[:, 1].copy(), dn[:, 2].copy()))
        self._zper = zper.reshape(self.H, self.W).numpy()

    def _instanced(self, d: dict, name: str, mesh, smooth, colors, uv, tex) -> None:
        d[f"grp_{name}"] = {"type": "shapegroup",
                            name: self._mesh(name, mesh, smooth, colors, uv, tex)}
        d[f"inst_{name}"] = {"type": "instance", "shapegroup": {"type": "ref", "id": f"grp_{name}"},
                             "to_world": self.mi.ScalarTransform4f(_parked_matrix().tolist())}
        self._bsdf[name] = f"grp_{name}.{name}.bsdf"
        self._inst.add(name)
        self._parked[name] = True

    def _mesh(self, name, mesh, smooth, colors, uv, tex):
        mi = self.mi
        v = np.asarray(mesh.vertices, np.float64)
        f = np.asarray(mesh.faces, np.int64)
        n = np.asarray(mesh.vertex_normals, np.float64) if smooth else None
        if tex is not None:
            base = tex
        elif colors is not None:
            base = {"type": "mesh_attribute", "name": "vertex_color"}
        else:
            base = {"type": "rgb", "value": [0.5, 0.5, 0.5]}
        bsdf = {"type": "principled", "base_color": base, "roughness": 0.5, "specular": 0.5,
                "metallic": 0.0}
        props = mi.Properties()
        props["bsdf"] = mi.load_dict(bsdf)
        m = mi.Mesh(name, len(v), len(f), props=props, has_vertex_normals=n is not None,
                    has_vertex_texcoords=uv is not None)
        p = mi.traverse(m)
        p["vertex_positions"] = mi.Float(np.ascontiguousarray(v, np.float32).ravel())
        p["faces"] = mi.UInt32(np.ascontiguousarray(f, np.uint32).ravel())
        if n is not None:
            p["vertex_normals"] = mi.Float(np.ascontiguousarray(n, np.float32).ravel())
        if uv is not None:
            p["vertex_texcoords"] = mi.Float(np.ascontiguousarray(uv, np.float32).ravel())
        p.update()
        if colors is not None:
            m.add_attribute("vertex_color", 3, mi.Float(np.ascontiguousarray(colors, np.float32).ravel()))
        self._rest[name] = (v, n)
        self._meshes[name] = m
        self._bsdf.setdefault(name, f"{name}.bsdf")
        return m

    def _pose_mesh(self, key: str, R: np.ndarray | None, t: np.ndarray | None) -> None:
        """Put mesh ``key`` at camera-frame pose (R, t); ``R=None`` parks it (shrunk to a point
        far behind the camera)."""
        mi = self.mi
        if R is None and self._parked.get(key):
            return  # already parked: the scene holds exactly the parked state
        self._parked[key] = R is None
        if key in self._inst:
            M = _parked_matrix() if R is None else np.block([[R, np.reshape(t, (3, 1))],
                                                              [np.zeros((1, 3)), np.ones((1, 1))]])
            self.params[f"inst_{key}.to_world"] = self._op(mi.AffineTransform4f(M.tolist()))
            return
        v, n = self._rest[key]
        if R is None:
            vv, nn = (v - v.mean(0)) * 1e-4 + _PARKED, n
        else:
            vv, nn = v @ R.T + t, None if n is None else n @ R.T
        self.params[f"{key}.vertex_positions"] = mi.Float(np.ascontiguousarray(vv, np.float32).ravel())
        if nn is not None:
            self.params[f"{key}.vertex_normals"] = mi.Float(np.ascontiguousarray(nn, np.float32).ravel())

    # Values go into the scene as *opaque* Dr.Jit variables: a literal would be baked into the
    # path tracer's kernel and every new value would recompile it.
    def _op(self, x):
        self.dr.make_opaque(x)
        return x

    def _f(self, x: float):
        return self.dr.opaque(self.mi.Float, float(x))

    def _v(self, cls, xs):
        return self._op(cls(*[float(x) for x in xs]))

    def _set_material(self, key: str, p: Placed, color: bool) -> None:
        mi = self.mi
        self.params[f"{self._bsdf[key]}.roughness.value"] = self._f(p.roughness)
        self.params[f"{self._bsdf[key]}.specular"] = self._f(p.specular)
        self.params[f"{self._bsdf[key]}.metallic.value"] = self._f(p.metallic)
        if color:
            self.params[f"{self._bsdf[key]}.base_color.value"] = self._v(mi.Color3f, p.color)

    def set_geometry(self, L: Layout) -> None:
        """Pose every mesh of ``L`` in the camera frame (unused ones are parked)."""
        Rc, tc = L.R_cw, L.t_cw
        used = {p.key: p for p in L.targets}
        for oid, key in self.obj_keys.items():
            p = used.get(oid)
            self._pose_mesh(key, None if p is None else Rc @ p.R, None if p is None else Rc @ p.t + tc)
        dused = {p.key: p for p in L.distractors}
        for k, key in enumerate(self.bank_keys):
            p = dused.get(k)
            self._pose_mesh(key, None if p is None else Rc @ p.R, None if p is None else Rc @ p.t + tc)
        if L.use_floor:
            self._pose_mesh("floor", Rc, tc)
        else:
            self._pose_mesh("floor", None, None)
        self.params.update()

    def set_appearance(self, L: Layout) -> None:
        """Materials, floor texture, environment and lights of ``L`` (all of them are set, so
        nothing of a previous layout survives: the scene is a function of ``L`` alone)."""
        mi = self.mi
        if L.floor_tex is None or L.env_tex is None:
            raise ValueError("set_appearance needs a layout with its environment drawn "
                             "(SceneSampler.environment)")
        Rc, tc = L.R_cw, L.t_cw
        default = Placed(-1, np.eye(3), np.zeros(3), np.zeros(3), 0.0, color=np.full(3, 0.5))
        used = {p.key: p for p in L.targets}
        for oid, key in self.obj_keys.items():
            self._set_material(key, used.get(oid, default), color=False)
        dused = {p.key: p for p in L.distractors}
        for k, key in enumerate(self.bank_keys):
            self._set_material(key, dused.get(k, default), color=True)
        self.params["floor.bsdf.base_color.data"] = mi.TensorXf(L.floor_tex)
        self.params["floor.bsdf.roughness.value"] = self._f(L.floor_roughness)
        self.params["floor.bsdf.specular"] = self._f(0.5)
        self.params["floor.bsdf.metallic.value"] = self._f(0.0)
        self.params["env.data"] = mi.TensorXf(L.env_tex)
        self.params["env.scale"] = self._f(L.env_scale)
        M = np.eye(4)
        M[:3, :3] = Rc
        self.params["env.to_world"] = self._op(mi.AffineTransform4f((M @ _ENV_Y_UP_TO_Z_UP).tolist()))
        for k in range(self.max_lights):
            if k < len(L.lights):
                pos, inten = L.lights[k]
                pc = Rc @ pos + tc
                self.params[f"light_{k}.position"] = self._v(mi.Point3f, pc)
                self.params[f"light_{k}.intensity.value"] = self._v(mi.Color3f, inten)
            else:
                self.params[f"light_{k}.position"] = self._v(mi.Point3f, _PARKED)
                self.params[f"light_{k}.intensity.value"] = self._v(mi.Color3f, np.zeros(3))
        self.params.update()

    def set_layout(self, L: Layout) -> None:
        """:meth:`set_geometry` and :meth:`set_appearance`."""
        self.set_geometry(L)
        self.set_appearance(L)

    def render_linear(self, seed: int, spp: int | None = None) -> np.ndarray:
        """Path-traced linear RGB (H, W, 3) float32 of the current layout."""
        img = self.mi.render(self.scene, seed=int(seed) & 0xFFFFFFFF,
                             spp=int(spp or self.rcfg.spp))
        return np.array(img, dtype=np.float32)[..., :3]

    _SRGB_LUT = np.round(_linear_to_srgb((np.arange(4096) + 0.5) / 4096.0) * 255.0).astype(np.uint8)

    @staticmethod
    def expose(linear: np.ndarray, target: float) -> np.ndarray:
        """Auto exposure (95th luminance percentile -> ``target``, gain in [1/8, 8]) and sRGB
        encoding (a 12-bit lookup table) -> uint8 (H, W, 3)."""
        lum = linear[::2, ::2] @ np.array([0.2126, 0.7152, 0.0722], np.float32)
        flat = lum.ravel()
        k = int(0.95 * (flat.size - 1))
        p95 = float(np.partition(flat, k)[k]) if flat.size else 1.0
        gain = float(np.clip(target / max(p95, 1e-6), 0.125, 8.0))
        idx = np.clip(linear * np.float32(gain * 4096.0), 0, 4095).astype(np.int32)
        return MitsubaScene._SRGB_LUT[idx]

    def raycast(self) -> tuple[np.ndarray, np.ndarray]:
        """Pixel-centre ray cast of the current geometry: (depth (H, W) float64 camera z in metres
        of the closest surface, 0 where the ray meets nothing; hit (H, W) int64 Dr.Jit registry
        id of the hit instance / floor (values of :attr:`shape_of`), -1 for none)."""
        dr, mi = self.dr, self.mi
        pi = self.scene.ray_intersect_preliminary(self._rays)
        # instanced meshes are identified by their instance, the floor by its shape
        inst = dr.reinterpret_array(mi.UInt32, pi.instance)
        ids = dr.select(inst != 0, inst, dr.reinterpret_array(mi.UInt32, pi.shape))
        t = np.array(pi.t, dtype=np.float64).reshape(self.H, self.W)
        idx = np.array(ids, dtype=np.int64).reshape(self.H, self.W)
        valid = np.isfinite(t) & (t < 1e4) & (idx > 0)
        return np.where(valid, t * self._zper, 0.0), np.where(valid, idx, -1)


# ----------------------------------------------------------------------------------------------
# annotation: masks and gt_info from the FeatureRenderer
# ----------------------------------------------------------------------------------------------

def calc_2d_bbox(mask: np.ndarray, offset: tuple[int, int] = (0, 0)) -> list[int]:
    """bop_toolkit ``calc_2d_bbox`` of a mask: ``[x_min, y_min, x_max - x_min, y_max - y_min]``
    (shifted by ``-offset``), ``[-1, -1, -1, -1]`` when empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    x0, y0 = int(xs.min()) - offset[0], int(ys.min()) - offset[1]
    return [x0, y0, int(xs.max() - xs.min()), int(ys.max() - ys.min())]


class Annotator:
    """Amodal masks of the targets of a :class:`Layout` with :class:`mrpe_dr.render.FeatureRenderer`
    (each object rendered alone at its GT pose), and BOP gt_info.

    The renderer also holds the distractor bank (``DISTRACTOR_ID0 + k``) and the floor
    (``FLOOR_ID``, world frame), so that :meth:`masks_fr_occluded` can render modal masks with
    every surface of the scene as occluder (a cross-check of the ray-cast ``mask_visib``).
    """

    def __init__(self, objects: dict[int, SynthObject], bank: list[trimesh.Trimesh],
                 floor: trimesh.Trimesh, K: np.ndarray, width: int, height: int,
                 variant: str = "llvm_ad_rgb"):
        from mrpe_dr.render import FeatureRenderer

        meshes: dict[int, trimesh.Trimesh] = {oid: o.mesh for oid, o in objects.items()}
        for k, m in enumerate(bank):
            meshes[DISTRACTOR_ID0 + k] = m
        meshes[FLOOR_ID] = floor
        self.fr = FeatureRenderer(meshes, variant=variant)
        self.K, self.W, self.H = np.asarray(K, np.float64), int(width), int(height)

    @staticmethod
    def scene_items(L: Layout) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """(FeatureRenderer id, R, t) in the camera frame of every target, distractor and the
        floor of ``L`` (targets first, in order)."""
        items = []
        for i in range(len(L.targets)):
            R, t = L.target_pose(i)
            items.append((L.targets[i].key, R, t))
        for p in L.distractors:
            items.append((DISTRACTOR_ID0 + p.key, L.R_cw @ p.R, L.R_cw @ p.t + L.t_cw))
        if L.use_floor:
            items.append((FLOOR_ID, L.R_cw, L.t_cw))
        return items

    def amodal(self, L: Layout) -> np.ndarray:
        """(N, H, W) bool amodal masks of the N targets (each object alone at its GT pose)."""
        n = len(L.targets)
        if n == 0:
            return np.zeros((0, self.H, self.W), bool)
        poses = [L.target_pose(i) for i in range(n)]
        out = self.fr.render([p.key for p in L.targets], np.stack([R for R, _ in poses]),
                             np.stack([t for _, t in poses]), self.K, self.H, self.W)
        return (out["mask"][:, 0].numpy() > 0.5).copy()

    def masks_fr_occluded(self, L: Layout) -> tuple[np.ndarray, np.ndarray]:
        """(mask, mask_visib) of the targets from the FeatureRenderer with all other targets, the
        distractors and the floor as occluders."""
        n = len(L.targets)
        items = self.scene_items(L)
        occ = [[it for j, it in enumerate(items) if j != i] for i in range(n)]
        out = self.fr.render([it[0] for it in items[:n]], np.stack([it[1] for it in items[:n]]),
                             np.stack([it[2] for it in items[:n]]), self.K, self.H, self.W,
                             occluders=occ)
        return ((out["mask"][:, 0].numpy() > 0.5).copy(),
                (out["mask_visib"][:, 0].numpy() > 0.5).copy())

    def full_silhouette(self, obj_id: int, R: np.ndarray, t: np.ndarray) -> tuple[int, list[int]]:
        """(px_count_all, bbox_obj) of the amodal silhouette on a canvas of 3W x 3H centred on the
        image (bop_toolkit's calc_gt_info), for objects truncated by the image border."""
        Kp = self.K.copy()
        Kp[0, 2] += self.W
        Kp[1, 2] += self.H
        out = self.fr.render([obj_id], R[None], t[None], Kp, 3 * self.H, 3 * self.W)
        m = out["mask"][0, 0].numpy() > 0.5
        return int(m.sum()), calc_2d_bbox(m, (self.W, self.H))

    def gt_info(self, L: Layout, mask: np.ndarray, visib: np.ndarray,
                depth: np.ndarray) -> list[dict]:
        """BOP scene_gt_info entries of the targets (see the module docstring)."""
        infos = []
        for i in range(len(L.targets)):
            m = mask[i]
            if _touches_border(m):
                R, t = L.target_pose(i)
                n_all, bbox = self.full_silhouette(L.targets[i].key, R, t)
                n_all = max(n_all, int(m.sum()))
            else:
                n_all, bbox = int(m.sum()), calc_2d_bbox(m)
            n_vis = int(visib[i].sum())
            infos.append({"bbox_obj": bbox, "bbox_visib": calc_2d_bbox(visib[i]),
                          "px_count_all": n_all, "px_count_valid": int((depth[m] > 0).sum()),
                          "px_count_visib": n_vis,
                          "visib_fract": float(n_vis / n_all) if n_all > 0 else 0.0})
        return infos


def _touches_border(m: np.ndarray) -> bool:
    return bool(m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any())


# ----------------------------------------------------------------------------------------------
# the generator
# ----------------------------------------------------------------------------------------------

def _drop_targets(L: Layout, keep: list[int]) -> Layout:
    L2 = dataclasses.replace(L, targets=[L.targets[i] for i in keep])
    if L.main >= 0:
        L2.main = keep.index(L.main) if L.main in keep else -1
    return L2


class _Engine:
    """Objects, distractors, sampler, Mitsuba scene and annotator of one dataset."""

    def __init__(self, cfg: SynthConfig, objects: dict[int, SynthObject], hide_env: bool = False):
        self.cfg = cfg
        self.objects = objects
        diam = 2 * float(np.median([o.radius for o in objects.values()]))
        lo, hi = cfg.distractor_size
        self.bank = make_distractor_bank(cfg.seed, cfg.distractor_bank, (lo * diam, hi * diam))
        self.floor = floor_mesh(cfg.render.floor_size)
        self.K = cfg.camera.K()
        self.W, self.H = cfg.camera.width, cfg.camera.height
        self.sampler = SceneSampler(objects, self.bank, cfg)
        self.annot = Annotator(objects, self.bank, self.floor, self.K, self.W, self.H,
                               cfg.render.variant)
        self.mits = MitsubaScene(objects, self.bank, self.floor, self.K, self.W, self.H, cfg.render,
                                 hide_env=hide_env)

    def evaluate(self, L: Layout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(mask, mask_visib, depth) of ``L``: amodal masks from the FeatureRenderer, one
        pixel-centre ray cast of the full scene for depth and visibility (``mask_visib`` = the
        amodal pixels whose closest surface is the object itself)."""
        mask = self.annot.amodal(L)
        self.mits.set_geometry(L)
        depth, hit = self.mits.raycast()
        idx = [self.mits.shape_of[self.mits.obj_keys[p.key]] for p in L.targets]
        visib = np.stack([mask[i] & (hit == idx[i]) for i in range(len(idx))]) if idx \
            else np.zeros_like(mask)
        return mask, visib, depth

    def layout(self, rng: np.random.Generator, mode: str, im_id: int):
        """A layout satisfying the mode's constraints, with the scene geometry set to it.
        Returns (layout, mask, mask_visib, depth, tries)."""
        cfg = self.cfg
        best = None
        for k in range(cfg.max_tries):
            L = self.sampler.sample(rng, mode, im_id)
            mask, visib, depth = self.evaluate(L)
            n_all = mask.reshape(len(L.targets), -1).sum(1)
            frac = visib.reshape(len(L.targets), -1).sum(1) / np.maximum(n_all, 1)
            if mode == "lm":
                m = mask[L.main]
                inside = n_all[L.main] > 0 and not _touches_border(m)
                score = float(frac[L.main]) if inside else -1.0
                ok = score >= cfg.test.lm_min_visib
            elif mode == "lmo":
                in_view = n_all > 0
                valid = int((frac[in_view] >= cfg.test.min_target_visib).sum())
                mean_v = float(frac[in_view].mean()) if in_view.any() else 1.0
                ok = valid >= 1 and mean_v <= cfg.test.lmo_max_mean_visib
                score = float(valid >= 1) - mean_v
            else:
                ok = bool((frac >= 0.1).any())
                score = float(frac.max()) if len(frac) else -1.0
            if ok:
                return L, mask, visib, depth, k + 1
            if best is None or score > best[0]:
                best = (score, L)
        L = best[1]
        if mode == "lm":  # last resort: remove everything that could hide the main object
            L = dataclasses.replace(L, targets=[L.targets[L.main]], distractors=[], main=0)
        mask, visib, depth = self.evaluate(L)
        return L, mask, visib, depth, cfg.max_tries

    def image(self, seed: int, mode: str, im_id: int) -> dict:
        """Render one image. Returns dict(rgb, depth, mask, visib, layout, gt, gt_info, synth)."""
        rng = np.random.default_rng(seed)
        L, mask, visib, depth, tries = self.layout(rng, mode, im_id)
        # targets without a pixel in the image are not annotated (they stay in the scene)
        keep = [i for i in range(len(L.targets)) if mask[i].any()]
        if len(keep) != len(L.targets):
            L = _drop_targets(L, keep)
            mask, visib = mask[keep], visib[keep]
        self.sampler.environment(rng, L)
        self.mits.set_appearance(L)
        rs = int(rng.integers(0, 2 ** 32))
        lin = self.mits.render_linear(rs)
        rgb = MitsubaScene.expose(lin, L.exposure)
        depth = np.where(depth * 1000.0 / self.cfg.depth_scale <= 65535.0, depth, 0.0)
        infos = self.annot.gt_info(L, mask, visib, depth)
        gts = []
        for i, p in enumerate(L.targets):
            R, t = L.target_pose(i)
            gts.append({"obj_id": int(p.key), "cam_R_m2c": R.reshape(-1).tolist(),
                        "cam_t_m2c": t.tolist()})
        synth = {"seed": int(seed), "render_seed": rs, "mode": mode, "tries": tries,
                 "main_gt_idx": int(L.main),
                 "distractors": [{"bank_index": int(p.key), "R_w": p.R.reshape(-1).tolist(),
                                  "t_w": p.t.tolist()} for p in L.distractors],
                 "lights": len(L.lights), "env_scale": L.env_scale, "exposure": L.exposure}
        return dict(rgb=rgb, depth=depth, mask=mask, visib=visib, layout=L, gt=gts,
                    gt_info=infos, synth=synth)


def _read_progress(path: Path) -> dict[int, dict]:
    """Records of the done images of a scene (a torn or corrupt last line is ignored)."""
    recs: dict[int, dict] = {}
    if not path.is_file():
        return recs
    with open(path, "rb") as f:
        lines = f.read().split(b"\n")
    for ln in lines:
        if not ln.strip():
            continue
        try:
            r = json.loads(ln.decode("utf-8"))
            recs[int(r["im_id"])] = r
        except (ValueError, KeyError, UnicodeDecodeError):
            continue  # an interrupted append: that image is redone
    return recs


def _append_progress(path: Path, rec: dict) -> None:
    data = (json.dumps(rec, sort_keys=True) + "\n").encode("utf-8")
    # a torn previous line (crash mid-append) must not swallow this record
    if path.is_file() and path.stat().st_size > 0:
        with open(path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            if f.read(1) != b"\n":
                data = b"\n" + data
    with open(path, "ab") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _records_from_jsons(root: Path, split: str, scene_id: int) -> dict[int, dict]:
    """Fallback when the progress log is missing: records from the scene JSON files."""
    p_cam = Path(bop.scene_camera_path(root, split, scene_id))
    p_gt, p_info = Path(bop.scene_gt_path(root, split, scene_id)), \
        Path(bop.scene_gt_info_path(root, split, scene_id))
    if not (p_cam.is_file() and p_gt.is_file() and p_info.is_file()):
        return {}
    cams, gts, infos = bop.load_scene_camera(p_cam), bop.load_scene_gt(p_gt), \
        bop.load_scene_gt_info(p_info)
    p_syn = Path(bop.scene_dir(root, split, scene_id)) / "scene_synth.json"
    syn = {int(k): v for k, v in json.loads(p_syn.read_text()).items()} if p_syn.is_file() else {}
    recs = {}
    for im in sorted(set(cams) & set(gts) & set(infos)):
        c = cams[im]
        recs[im] = {"im_id": im,
                    "camera": {"cam_K": c["cam_K"].reshape(-1).tolist(),
                               "depth_scale": c["depth_scale"],
                               "cam_R_w2c": c["cam_R_w2c"].reshape(-1).tolist(),
                               "cam_t_w2c": c["cam_t_w2c"].tolist()},
                    "gt": [{"obj_id": g["obj_id"], "cam_R_m2c": g["cam_R_m2c"].reshape(-1).tolist(),
                            "cam_t_m2c": g["cam_t_m2c"].tolist()} for g in gts[im]],
                    "gt_info": [{k: e[k] for k in ("bbox_obj", "bbox_visib", "px_count_all",
                                                   "px_count_valid", "px_count_visib",
                                                   "visib_fract")} for e in infos[im]],
                    "synth": syn.get(im, {})}
    return recs


def _write_scene_jsons(root: Path, split: str, scene_id: int, recs: dict[int, dict]) -> None:
    cams, gts, infos, syn = {}, {}, {}, {}
    for im in sorted(recs):
        r = recs[im]
        c = r["camera"]
        cams[im] = {"cam_K": np.reshape(c["cam_K"], (3, 3)), "depth_scale": c["depth_scale"],
                    "cam_R_w2c": np.reshape(c["cam_R_w2c"], (3, 3)),
                    "cam_t_w2c": np.asarray(c["cam_t_w2c"])}
        gts[im] = [{"obj_id": g["obj_id"], "cam_R_m2c": np.reshape(g["cam_R_m2c"], (3, 3)),
                    "cam_t_m2c": np.asarray(g["cam_t_m2c"])} for g in r["gt"]]
        infos[im] = r["gt_info"]
        syn[str(im)] = r.get("synth", {})
    bop.save_scene_camera(bop.scene_camera_path(root, split, scene_id), cams)
    bop.save_scene_gt(bop.scene_gt_path(root, split, scene_id), gts)
    bop.save_scene_gt_info(bop.scene_gt_info_path(root, split, scene_id), infos)
    _save_json(Path(bop.scene_dir(root, split, scene_id)) / "scene_synth.json", syn)


def _save_image_files(root: Path, split: str, scene_id: int, im_id: int, out: dict,
                      depth_scale: float) -> None:
    bop.save_image(bop.rgb_path(root, split, scene_id, im_id, ".png"), out["rgb"])
    bop.save_depth(bop.depth_path(root, split, scene_id, im_id), out["depth"], depth_scale)
    for gi in range(len(out["gt"])):
        bop.save_mask(bop.mask_path(root, split, scene_id, im_id, gi), out["mask"][gi])
        bop.save_mask(bop.mask_visib_path(root, split, scene_id, im_id, gi), out["visib"][gi])


def _test_targets(root: Path, recs_by_scene: dict[int, dict[int, dict]], min_visib: float) -> list:
    """BOP19 targets: lm scene -> its main target; lmo scene -> all instances with
    visib_fract >= min_visib, counted per object."""
    out = []
    for sid in sorted(recs_by_scene):
        for im in sorted(recs_by_scene[sid]):
            r = recs_by_scene[sid][im]
            counts: dict[int, int] = {}
            main = r.get("synth", {}).get("main_gt_idx", -1)
            for gi, (g, inf) in enumerate(zip(r["gt"], r["gt_info"])):
                if sid == TEST_SCENES["lm"] and gi != main:
                    continue
                if inf["visib_fract"] >= min_visib:
                    counts[g["obj_id"]] = counts.get(g["obj_id"], 0) + 1
            for oid in sorted(counts):
                out.append({"im_id": im, "inst_count": counts[oid], "obj_id": oid,
                            "scene_id": sid})
    return out


def write_contact_sheet(root: str | os.PathLike, split: str, n_images: int = 12,
                        tile_width: int = 320) -> Path | None:
    """``<root>/<split>_contact_sheet.png``: up to ``n_images`` images of the split (spread over
    its scenes) with the ``mask_visib`` contour of every instance in a per-object colour and its
    obj id. Returns the path (None if the split has no image)."""
    from mrpe_dr.viz import PALETTE, contact_sheet, draw_mask_contour, put_label, save_png

    root = Path(root)
    try:
        scenes = bop.list_scenes(root, split)
    except bop.BopError:
        return None
    picks: list[tuple[int, int, list]] = []
    per_scene = {}
    for sid in scenes:
        p = Path(bop.scene_gt_path(root, split, sid))
        if p.is_file():
            per_scene[sid] = bop.load_scene_gt(p)
    if not per_scene or n_images <= 0:
        return None
    k = 0
    while len(picks) < n_images and any(per_scene.values()):
        for sid in sorted(per_scene):
            ims = sorted(per_scene[sid])
            if k < len(ims) and len(picks) < n_images:
                picks.append((sid, ims[k], per_scene[sid][ims[k]]))
        k += 1
        if all(k >= len(v) for v in per_scene.values()):
            break
    tiles, labels = [], []
    for sid, im, gts in picks:
        img = bop.load_image(bop.rgb_path(root, split, sid, im))
        h = int(round(img.shape[0] * tile_width / img.shape[1]))
        tile = cv2.resize(img, (tile_width, h), interpolation=cv2.INTER_AREA)
        for gi, g in enumerate(gts):
            mp = bop.mask_visib_path(root, split, sid, im, gi)
            if not os.path.isfile(mp):
                continue
            m = cv2.resize(bop.load_mask(mp).astype(np.uint8), (tile_width, h),
                           interpolation=cv2.INTER_NEAREST) > 0
            col = PALETTE[g["obj_id"] % len(PALETTE)]
            draw_mask_contour(tile, m, col, 1)
            ys, xs = np.nonzero(m)
            if len(xs):
                put_label(tile, str(g["obj_id"]), (int(xs.mean()) - 4, int(ys.mean()) + 4),
                          tuple(int(c) for c in col), 0.35)
        tiles.append(tile)
        labels.append(f"scene {sid} im {im}")
    sheet = contact_sheet(tiles, cols=min(4, len(tiles)), labels=labels)
    return save_png(root / f"{split}_contact_sheet.png", sheet)


def _remove_stale_temps(folder: Path) -> int:
    """Delete the temporary files (``.<name>.<x>.tmp``) that an interrupted atomic write left in
    ``folder`` and its sub-folders; returns how many."""
    n = 0
    if not folder.is_dir():
        return 0
    for dirpath, _, files in os.walk(folder):
        for f in files:
            if f.startswith(".") and f.endswith(".tmp"):
                try:
                    os.unlink(os.path.join(dirpath, f))
                    n += 1
                except OSError:
                    pass
    return n


def _Lock(root: Path):
    """``<out_dir>/.synth.lock``: one generator per output folder (:class:`mrpe_dr.runs.RunLock`;
    a lock left by a dead process is taken over)."""
    from mrpe_dr.runs import RunLock

    return RunLock(root, ".synth.lock", "synth", error=SynthError)


def _plan(cfg: SynthConfig) -> list[tuple[str, int, str, int]]:
    """(split, scene_id, mode, n_images) of every scene to generate."""
    plan = []
    if "train_pbr" in cfg.splits:
        n, per = cfg.train_pbr.num_images, cfg.train_pbr.images_per_scene
        for s in range(math.ceil(n / per)):
            plan.append(("train_pbr", s, "pbr", min(per, n - s * per)))
    if "test" in cfg.splits:
        if cfg.test.lm_images:
            plan.append(("test", TEST_SCENES["lm"], "lm", cfg.test.lm_images))
        if cfg.test.lmo_images:
            plan.append(("test", TEST_SCENES["lmo"], "lmo", cfg.test.lmo_images))
    return plan


def _check_existing(root: Path, cfg: SynthConfig) -> dict | None:
    p = root / "dataset_info.json"
    if not p.is_file():
        return None
    try:
        info = json.loads(p.read_text())
    except ValueError as e:
        raise SynthError(f"{p}: malformed JSON ({e}); delete it or choose another out_dir") from None
    old = info.get("fingerprint")
    new = _fingerprint(cfg)
    if old != json.loads(json.dumps(new)):
        diff = _diff_keys(old or {}, json.loads(json.dumps(new)))
        raise SynthError(f"{root} holds a dataset generated with another config (keys that differ: "
                         f"{', '.join(diff[:8]) or 'format'}); resume with the same config, or "
                         f"choose another out_dir (only {', '.join(_RESUMABLE_KEYS)} may change)")
    return info


def _write_dataset_info(root: Path, cfg: SynthConfig, objects: dict[int, SynthObject],
                        stats: dict) -> None:
    info = {
        "format_version": _FORMAT_VERSION,
        "generator": "mrpe_dr.synth.generate",
        "seed": cfg.seed,
        "per_image_seed": "numpy SeedSequence([seed, zlib.crc32(split), scene_id, im_id]); "
                          "scene_synth.json holds each image's seed",
        "objects_source": cfg.objects,
        "objects": {str(k): o.name for k, o in objects.items()},
        "test_scenes": {str(v): k for k, v in TEST_SCENES.items()},
        "distractor_ids_in_feature_renderer": DISTRACTOR_ID0,
        "bbox_obj": "amodal silhouette on a 3W x 3H canvas (bop_toolkit calc_gt_info), unclipped",
        "config": to_dict(cfg),
        "fingerprint": _fingerprint(cfg),
        "stats": stats,
    }
    _save_json(root / "dataset_info.json", info)


def generate(cfg: SynthConfig, progress: bool = True, stop_after: int | None = None,
             log: Callable[[str], None] = print) -> dict:
    """Generate (or resume) the dataset of ``cfg`` in ``cfg.out_dir``.

    Args:
        progress: show a tqdm bar.
        stop_after: render at most this many new images, then return (tests, demos).
        log: where messages go.
    Returns:
        dict(root, rendered (new images), skipped (already done), seconds (rendering loop),
        images_per_s, image_seconds (per new image, files included), complete (every planned
        image exists), contact_sheets, stats).
    """
    _check_source(cfg)  # before anything is created
    root = Path(cfg.out_dir)
    root.mkdir(parents=True, exist_ok=True)
    with _Lock(root):
        return _generate(cfg, progress, stop_after, log)


def _generate(cfg: SynthConfig, progress: bool, stop_after: int | None,
              log: Callable[[str], None]) -> dict:
    from tqdm import tqdm

    root = Path(cfg.out_dir)
    root.mkdir(parents=True, exist_ok=True)
    prev = _check_existing(root, cfg)
    models = Path(bop.models_dir(root))
    need_models = not (models / "models_info.json").is_file()
    objects = load_objects(cfg, root if need_models else None)
    stats = (prev or {}).get("stats", {})
    _write_dataset_info(root, cfg, objects, stats)
    save_resolved(cfg, root, "synth_config.yaml")
    bop.save_camera_json(bop.camera_path(root), cfg.camera.K(), cfg.camera.width,
                         cfg.camera.height, cfg.depth_scale)

    plan = _plan(cfg)
    done: dict[tuple[str, int], dict[int, dict]] = {}
    todo_total = 0
    for split, sid, mode, n in plan:
        sdir = Path(bop.scene_dir(root, split, sid))
        _remove_stale_temps(sdir)
        recs = _read_progress(sdir / _PROGRESS)
        if not recs:
            recs = _records_from_jsons(root, split, sid)
        done[(split, sid)] = recs
        todo_total += sum(1 for im in range(n) if im not in recs)
    if stop_after is not None:
        todo_total = min(todo_total, stop_after)
    engine = _Engine(cfg, objects) if todo_total else None
    rendered = skipped = 0
    image_seconds: list[float] = []
    t0 = time.time()
    bar = tqdm(total=todo_total, disable=not progress, unit="img", dynamic_ncols=True)
    try:
        for split, sid, mode, n in plan:
            recs = done[(split, sid)]
            sdir = Path(bop.scene_dir(root, split, sid))
            log_path = sdir / _PROGRESS
            since_flush = 0
            todo = [im for im in range(n) if im not in recs]
            skipped += n - len(todo)
            for im in todo:
                if stop_after is not None and rendered >= stop_after:
                    break
                bar.set_description(f"{split} {sid:06d} ({mode})")
                t_im = time.time()
                seed = image_seed(cfg.seed, split, sid, im)
                out = engine.image(seed, mode, im)
                _save_image_files(root, split, sid, im, out, cfg.depth_scale)
                L = out["layout"]
                rec = {"im_id": im,
                       "camera": {"cam_K": engine.K.reshape(-1).tolist(),
                                  "depth_scale": cfg.depth_scale,
                                  "cam_R_w2c": L.R_cw.reshape(-1).tolist(),
                                  "cam_t_w2c": L.t_cw.tolist()},
                       "gt": out["gt"], "gt_info": out["gt_info"], "synth": out["synth"]}
                rec = json.loads(json.dumps(rec, sort_keys=True))  # the same as read back
                sdir.mkdir(parents=True, exist_ok=True)
                _append_progress(log_path, rec)
                recs[im] = rec
                image_seconds.append(time.time() - t_im)
                rendered += 1
                since_flush += 1
                bar.update(1)
                if since_flush >= cfg.flush_every:
                    _write_scene_jsons(root, split, sid, recs)
                    since_flush = 0
            if recs:
                _write_scene_jsons(root, split, sid, recs)
            if stop_after is not None and rendered >= stop_after:
                break
    finally:
        bar.close()
        for (split, sid), recs in done.items():  # keep the JSONs in step with the log
            if recs:
                _write_scene_jsons(root, split, sid, recs)
    secs = time.time() - t0
    # test targets and stats
    test_recs = {sid: recs for (split, sid), recs in done.items() if split == "test" and recs}
    if test_recs:
        bop.save_test_targets(bop.test_targets_path(root),
                              _test_targets(root, test_recs, cfg.test.min_target_visib))
    stats = {}
    for (split, sid), recs in sorted(done.items()):
        vf = [inf["visib_fract"] for r in recs.values() for inf in r["gt_info"]]
        stats[f"{split}/{sid:06d}"] = {
            "images": len(recs), "instances": len(vf),
            "visib_fract_mean": float(np.mean(vf)) if vf else None,
            "visib_fract_hist_0_1_by_0.1": np.histogram(vf, bins=10, range=(0, 1))[0].tolist()
            if vf else []}
    _write_dataset_info(root, cfg, objects, stats)
    sheets = {}
    if cfg.contact_sheet_images:
        for split in sorted({p[0] for p in plan}):
            sheets[split] = write_contact_sheet(root, split, cfg.contact_sheet_images)
    ips = rendered / secs if rendered and secs > 0 else 0.0
    complete = all(len(done[(s, i)]) >= n for s, i, _, n in plan)
    log(f"synth: {rendered} images rendered, {skipped} already done, {secs:.1f} s "
        f"({ips:.2f} images/s) -> {root}" + ("" if complete else " (incomplete: rerun to resume)"))
    return {"root": str(root), "rendered": rendered, "skipped": skipped, "seconds": secs,
            "images_per_s": ips, "image_seconds": image_seconds, "complete": complete,
            "contact_sheets":
            {k: str(v) if v else None for k, v in sheets.items()}, "stats": stats}
