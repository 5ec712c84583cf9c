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

Modules
    This module re-exports the generator's names; the code lives in
    :mod:`~mrpe_dr.synth.config` (config dataclasses, resume fingerprint, per-image seeds),
    :mod:`~mrpe_dr.synth.objects` (target objects, distractor bank, floor),
    :mod:`~mrpe_dr.synth.appearance` (colours, floor/environment textures, light colours),
    :mod:`~mrpe_dr.synth.layout` (placement and cameras: :class:`SceneSampler`),
    :mod:`~mrpe_dr.synth.scene` (the Mitsuba scene), :mod:`~mrpe_dr.synth.annotate` (masks,
    gt_info) and :mod:`~mrpe_dr.synth.engine` (one image, plan, resume, writers,
    :func:`generate`).
"""

from __future__ import annotations

from .annotate import DISTRACTOR_ID0, FLOOR_ID, Annotator, calc_2d_bbox
from .appearance import blackbody_rgb
from .config import (TEST_SCENES, CameraConfig, PbrConfig, RenderConfig, SynthConfig, SynthError,
                     TestConfig, image_seed)
from .engine import generate, write_contact_sheet
from .layout import Layout, Placed, SceneSampler
from .objects import SynthObject, floor_mesh, load_objects, make_distractor_bank
from .scene import MitsubaScene

__all__ = [
    "CameraConfig", "RenderConfig", "PbrConfig", "TestConfig", "SynthConfig", "SynthError",
    "SynthObject", "Layout", "Placed", "load_objects", "make_distractor_bank", "floor_mesh",
    "image_seed", "SceneSampler", "MitsubaScene", "Annotator", "generate", "write_contact_sheet",
    "calc_2d_bbox", "blackbody_rgb", "DISTRACTOR_ID0", "FLOOR_ID", "TEST_SCENES",
]
