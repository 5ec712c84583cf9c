"""Checks of BOP inputs that are not about one field's type: is a matrix a rotation, does an image,
mask or depth file have the camera's size. Each check raises :class:`mrpe_dr.data.bop.BopError`
naming the file, the entry and what was expected (or returns a reason, for the callers that count
instead of failing).

Rotations
    bop_toolkit scores the rotations of results and ground truth as they are: it never
    orthonormalises nor rejects them, and the official ground truth itself is orthonormal only to
    about 1e-2 (LM-O test: max ``|R R^T - I|`` ~ 1e-2, median ~ 2e-3). We do the same for every
    matrix that *is* a rotation up to such float noise and reject only what is not one at all:
    a wrong shape, non-finite values, ``det(R) <= 0`` (a reflection or a degenerate matrix), or
    ``max |R R^T - I| > ROTATION_TOL`` (0.1: ten times the worst noise of the official ground
    truth, while a scaled matrix such as ``2 R`` is off by 3 and all zeros by 1).

Image sizes
    Every RGB, mask and depth image of a split must have the camera's size: ``width`` x
    ``height`` of the dataset's ``camera.json`` when it exists, else the size of the first RGB
    image of the split. A depth image at half size would make VSD compare the wrong pixels and a
    mask at another size would make the mask losses meaningless, so both are errors.
    :func:`image_size` reads only the PNG / JPEG header (no decoding).
"""

from __future__ import annotations

import os
import struct

import numpy as np

from . import bop

__all__ = ["ROTATION_TOL", "NOISE_TOL", "rotation_problem", "orthonormality_error",
           "check_rotation", "nearest_rotation", "image_size", "check_image_size", "expected_image_size",
           "check_split_image_sizes", "check_mesh"]

ROTATION_TOL = 0.1
"""Largest ``max |R R^T - I|`` of a matrix still scored as a rotation (module docstring)."""
NOISE_TOL = 1e-3
"""Above this (and up to ROTATION_TOL) a rotation is scored as it is, and the report counts it."""


def orthonormality_error(R) -> float:
    """``max |R R^T - I|`` of a (3, 3) matrix (inf for a non-finite one)."""
    R = np.asarray(R, np.float64).reshape(3, 3)
    if not np.all(np.isfinite(R)):
        return float("inf")
    return float(np.abs(R @ R.T - np.eye(3)).max())


def rotation_problem(R, tol: float = ROTATION_TOL) -> str | None:
    """Why ``R`` is not a rotation matrix (None when it is one, up to ``tol``)."""
    try:
        R = np.asarray(R, np.float64)
    except (TypeError, ValueError):
        return "expected a 3x3 rotation matrix, got a non-numeric value"
    if R.size != 9:
        return f"expected a 3x3 rotation matrix, got {R.size} values"
    R = R.reshape(3, 3)
    if not np.all(np.isfinite(R)):
        return "expected a 3x3 rotation matrix, got non-finite values"
    det = float(np.linalg.det(R))
    if not det > 0:
        return (f"expected a rotation matrix (det = +1), got det {det:.3g} "
                f"({'a reflection' if det < 0 else 'a degenerate matrix'})")
    err = orthonormality_error(R)
    if err > tol:
        return (f"expected a rotation matrix (max |R R^T - I| <= {tol}), got "
                f"max |R R^T - I| = {err:.3g}")
    return None


def nearest_rotation(R) -> np.ndarray:
    """The rotation closest to ``R`` in the Frobenius norm (``U V^T`` of its SVD, det +1);
    ``R`` itself when it is orthonormal to 1e-9. For rendering only: Mitsuba needs rigid
    poses; the errors are computed with ``R`` as it is."""
    R = np.asarray(R, np.float64).reshape(3, 3)
    if orthonormality_error(R) <= 1e-9:
        return R
    U, _, Vt = np.linalg.svd(R)
    if np.linalg.det(U @ Vt) < 0:
        U[:, -1] *= -1
    return U @ Vt


def check_rotation(R, path, where: str, field: str) -> None:
    """Raise BopError naming ``path``, ``where`` (e.g. ``im_id 3 gt 1``) and ``field`` when ``R``
    is not a rotation (:func:`rotation_problem`)."""
    why = rotation_problem(R)
    if why is not None:
        raise bop.BopError(f"{where}: field '{field}': {why}", path, field)


def check_mesh(model: dict, path) -> dict:
    """Refuse an object model (:func:`mrpe_dr.data.bop.read_ply` dict) that cannot be rendered
    or measured: no triangle, or all vertices at one point (zero extent). Returns ``model``."""
    pts, faces = model["pts"], model["faces"]
    if len(pts) == 0:
        raise bop.BopError("the model has no vertex (expected a triangle mesh)", path, "vertex")
    if len(faces) == 0:
        raise bop.BopError(f"the model has {len(pts)} vertices but no face (expected a triangle "
                           f"mesh: the renderer draws faces)", path, "face")
    if float(np.ptp(pts, axis=0).max()) <= 0:
        raise bop.BopError(f"all {len(pts)} vertices of the model are identical (expected a mesh "
                           f"with a non-zero extent)", path, "vertex")
    return model


# ----------------------------------------------------------------------------------------------
# image sizes
# ----------------------------------------------------------------------------------------------

_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _png_size(head: bytes):
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR" and len(head) >= 24:
        w, h = struct.unpack(">II", head[16:24])
        return int(w), int(h)
    return None


def _jpeg_size(f):
    f.seek(2)
    while True:
        b = f.read(1)
        while b and b != b"\xff":
            b = f.read(1)
        while b == b"\xff":
            b = f.read(1)
        if not b:
            return None
        marker = b[0]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            continue
        seg = f.read(2)
        if len(seg) < 2:
            return None
        n = struct.unpack(">H", seg)[0]
        if marker in _JPEG_SOF:
            data = f.read(5)
            if len(data) < 5:
                return None
            h, w = struct.unpack(">HH", data[1:5])
            return int(w), int(h)
        f.seek(n - 2, os.SEEK_CUR)


def image_size(path) -> tuple[int, int]:
    """``(width, height)`` of a PNG or JPEG file from its header (other formats are decoded).
    A missing, empty or unreadable file raises BopError naming it."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise bop.BopError("image file not found (expected an existing file)", path)
    with open(path, "rb") as f:
        head = f.read(32)
        if not head:
            raise bop.BopError("empty image file (0 bytes; expected a PNG/JPEG file)", path)
        size = _png_size(head)
        if size is None and head[:2] == b"\xff\xd8":
            size = _jpeg_size(f)
    if size is None:
        import cv2

        from .bop.images import decode_image_file

        im = decode_image_file(path, cv2.IMREAD_UNCHANGED)
        size = (int(im.shape[1]), int(im.shape[0]))
    return size


def expected_image_size(root, split: str, first_rgb: str | None = None):
    """``((width, height), source)``: the size every image of the split must have and where it
    comes from (``camera.json``, or the first RGB image ``first_rgb``); ``(None, None)`` when
    neither is available."""
    cam = bop.camera_path(root)
    if os.path.isfile(cam):
        c = bop.load_camera_json(cam)
        return (int(c["width"]), int(c["height"])), f"{cam} (width, height)"
    if first_rgb is not None:
        try:
            return image_size(first_rgb), f"the first image of the split, {first_rgb}"
        except bop.BopError:
            return None, None
    return None, None


def check_image_size(path, size_wh, expected_wh, source: str, what: str = "image") -> None:
    """Raise BopError naming ``path`` when its ``(width, height)`` differs from the expected one."""
    if expected_wh is None or tuple(size_wh) == tuple(expected_wh):
        return
    raise bop.BopError(f"{what} is {size_wh[0]}x{size_wh[1]} pixels, expected "
                       f"{expected_wh[0]}x{expected_wh[1]} (width x height, from {source})",
                       path, what)


def check_split_image_sizes(root, split: str, paths, skip_unreadable: bool = False,
                            require: bool = False) -> int:
    """Check that every file of ``paths`` (``(path, what)`` pairs: ``what`` is ``rgb``, ``mask``,
    ``depth``...) has the split's image size (:func:`expected_image_size`, from the first
    ``rgb`` path when there is no camera.json). Missing files are not checked (their readers say
    so) unless ``require``: then a missing file is an error here. ``skip_unreadable``: an empty or undecodable file is left to the caller
    (which skips and counts it) instead of raising. Returns the number of files checked."""
    paths = list(dict.fromkeys((os.fspath(p), w) for p, w in paths))
    first_rgb = next((p for p, w in paths if w == "rgb" and os.path.isfile(p)), None)
    expected, source = expected_image_size(root, split, first_rgb)
    n = 0
    for p, what in paths:
        if require and not os.path.isfile(p):
            raise bop.BopError(f"{what} file not found (expected an existing file)", p, what)
        if expected is None or not os.path.isfile(p):
            continue
        try:
            size = image_size(p)
        except bop.BopError:
            if skip_unreadable:
                continue
            raise
        check_image_size(p, size, expected, source, what)
        n += 1
    return n
