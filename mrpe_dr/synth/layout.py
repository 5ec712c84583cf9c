"""Scene layouts: where the targets, distractors, camera and lights of one image are
(:class:`Placed`, :class:`Layout`), and :class:`SceneSampler`, which draws them for the modes
``pbr``, ``lm`` and ``lmo`` (placement without overlap, cameras on a hemisphere, appearance)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import trimesh

from .appearance import _random_color, blackbody_rgb, env_texture, floor_texture
from .config import SynthConfig
from .objects import SynthObject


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

