"""Geometry core of mrpe_dr (pure torch; cv2 only for the image warp).

Conventions shared by every submodule (details in each module's docstring):

* Pose ``x_cam = R x_obj + t``, OpenCV camera (x right, y down, z forward), metres.
* Pixel ``(u, v)`` covers ``[u, u + 1) x [v, v + 1)`` of the image plane of ``K``; its ray passes
  through ``(u + 0.5, v + 0.5)``; projections return continuous coordinates (``floor`` = index).
* Crops: ``K_crop = S T K`` (:func:`crop_intrinsics`); :func:`crop_image` warps consistently.
* 6D rotations are the first two *columns* of ``R``; :data:`IDENTITY_6D` is the identity.
* Allocentric rotation ``R_allo = R_ray(t)^T R_ego`` with ``R_ray(t)`` the minimal rotation taking
  ``(0, 0, 1)`` onto ``t / |t|``.

Modules: :mod:`.rotations`, :mod:`.symmetry`, :mod:`.camera`, :mod:`.encoding`, :mod:`.updates` (Algorithm 1 and
the plain CosyPose update), :mod:`.voting` (medoids), :mod:`.grid` (DProST grid loss).
``mitsuba_camera`` (OpenCV -> Mitsuba sensor dicts) is not imported here: it needs Mitsuba.
"""

from .camera import (backproject, camera_pixel_directions, camera_rays, crop_affine_cv2,
                     crop_box_from_bbox, crop_image, crop_intrinsics, focal_mean,
                     object_ray_directions, pixel_centers, project_camera_points, project_points,
                     transform_points)
from .encoding import (GATE_AMPLITUDE, decode_positional_encoding, decode_positional_encoding_image,
                       normalization_params, normalize_coords, pe_channels, positional_encoding,
                       positional_encoding_image)
from .grid import grid_loss, grid_pixels, grid_points_camera
from .rotations import (IDENTITY_6D, allocentric_to_egocentric, axis_angle_to_matrix,
                        egocentric_to_allocentric, geodesic_distance, geodesic_distance_safe,
                        matrix_to_axis_angle, matrix_to_rotation_6d, random_rotations, ray_rotation,
                        rotation_6d_to_matrix)
from .symmetry import canonical_symmetric_pose, symmetric_poses
from .updates import plain_update, plain_update_target, untangled_update, untangled_update_target
from .voting import (medoid_pose, medoid_rotation, medoid_rotation_index, medoid_translation,
                     medoid_translation_index, rotation_medoid_scores, translation_medoid_scores)

__all__ = [
    # rotations
    "IDENTITY_6D", "rotation_6d_to_matrix", "matrix_to_rotation_6d", "geodesic_distance",
    "geodesic_distance_safe", "axis_angle_to_matrix", "matrix_to_axis_angle", "random_rotations",
    "ray_rotation", "egocentric_to_allocentric", "allocentric_to_egocentric",
    # symmetry
    "symmetric_poses", "canonical_symmetric_pose",
    # camera
    "transform_points", "project_camera_points", "project_points", "backproject",
    "object_ray_directions", "pixel_centers", "camera_pixel_directions", "camera_rays",
    "crop_box_from_bbox", "crop_intrinsics", "crop_affine_cv2", "crop_image", "focal_mean",
    # encoding
    "normalization_params", "normalize_coords", "positional_encoding", "positional_encoding_image",
    "pe_channels", "decode_positional_encoding", "decode_positional_encoding_image", "GATE_AMPLITUDE",
    # updates
    "untangled_update", "untangled_update_target", "plain_update", "plain_update_target",
    # voting
    "rotation_medoid_scores", "translation_medoid_scores", "medoid_rotation_index",
    "medoid_translation_index", "medoid_rotation", "medoid_translation", "medoid_pose",
    # grid
    "grid_pixels", "grid_points_camera", "grid_loss",
]
