"""Configuration of the synthetic-dataset generator: the typed config dataclasses (camera, path
tracer, train_pbr and test splits), the keys a resumed run may change, and the per-image seeds.

What the generator renders and writes: :mod:`mrpe_dr.synth.generate`.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mrpe_dr.config import to_dict
from mrpe_dr.render import Variant

#: scene ids of the test split's modes
TEST_SCENES = {"lm": 1, "lmo": 2}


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
    variant: Variant = "llvm_ad_rgb"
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
