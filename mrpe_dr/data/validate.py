"""Checks of BOP inputs that are not about one field's type: is a matrix a rotation, does an image,
mask or depth file have the camera's size. Each check raises :class:`mrpe_dr.data.bop.BopError`
naming the file, the entry and what was expected (or returns a reason, for the callers that count
instead of failing).

Rotations and meshes
    :mod:`mrpe_dr.data.bop.checks` (re-exported here): a matrix is scored as a rotation up to
    float noise (``ROTATION_TOL``), a mesh must have faces and a non-zero extent.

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

from . import bop
from .bop.checks import (NOISE_TOL, ROTATION_TOL, check_mesh, check_rotation,  # noqa: F401
                         nearest_rotation, orthonormality_error, rotation_problem)

__all__ = ["ROTATION_TOL", "NOISE_TOL", "rotation_problem", "orthonormality_error",
           "check_rotation", "nearest_rotation", "image_size", "check_image_size", "expected_image_size",
           "check_split_image_sizes", "check_mesh"]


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
