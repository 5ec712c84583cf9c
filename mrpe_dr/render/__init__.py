"""Mitsuba 3 / Dr.Jit rendering for mrpe_dr: scenes from trimesh meshes, our AOV integrator, the
batched feature renderer of the training and inference loops, and Dr.Jit <-> torch interop.

Variant: ``llvm_ad_rgb`` (CPU) by default, ``cuda_ad_rgb`` selectable. The Mitsuba variant is a
process-wide setting; :func:`set_variant` sets it once and registers our plugins (the
``mrpe_aov`` integrator and the ``mrpe_pinhole`` sensor) for it, and raises if another variant is
already active. Every class here that needs Mitsuba calls :func:`ensure_variant` (default variant
unless one was set).

Conventions (OpenCV camera, pixel centres at +0.5, depth = camera z, normalized object
coordinates) are fixed in :mod:`mrpe_dr.geometry.mitsuba_camera` and ``docs/render.md``.

Modules: :mod:`.scene` (``mi.Mesh`` from trimesh, scenes), :mod:`.integrator` (``mrpe_aov``),
:mod:`.sensor` (``mrpe_pinhole``), :mod:`.features` (:class:`FeatureRenderer`), :mod:`.colors`
(:class:`SurfaceColors`, surface colour from coordinates for the 'rgb' feature), :mod:`.interop`
(projection and grid loss in Dr.Jit, wrapped for torch).
"""

from __future__ import annotations

import typing
from typing import Literal

import mrpe_dr  # noqa: F401  (selects a usable libLLVM before Dr.Jit is imported)

__all__ = ["Variant", "DEFAULT_VARIANT", "SUPPORTED_VARIANTS", "VariantError", "set_variant", "ensure_variant", "variant",
           "variant_problem",
           "FeatureRenderer", "SurfaceColors"]

Variant = Literal["llvm_ad_rgb", "cuda_ad_rgb"]
"""A Mitsuba variant we support (the type of the configs' ``variant`` keys)."""
DEFAULT_VARIANT = "llvm_ad_rgb"
SUPPORTED_VARIANTS = typing.get_args(Variant)

class VariantError(RuntimeError):
    """A different Mitsuba variant is already active in this process."""


def variant() -> str | None:
    """The active Mitsuba variant (None if none was set yet)."""
    import mitsuba as mi

    return mi.variant()


def variant_problem(name: str) -> str | None:
    """Why ``name`` cannot be used as the renderer's variant in this process (None if it can):
    not one we support, missing from this Mitsuba build, its Dr.Jit backend unavailable (no CUDA
    for ``cuda_ad_rgb``), or another variant already active."""
    import drjit as dr
    import mitsuba as mi

    if name not in SUPPORTED_VARIANTS:
        return f"expected one of {list(SUPPORTED_VARIANTS)}, got {name!r}"
    if name not in mi.variants():
        return f"this Mitsuba build has no variant {name!r} (available: {mi.variants()})"
    backend = dr.JitBackend.CUDA if name.startswith("cuda") else dr.JitBackend.LLVM
    if not dr.has_backend(backend):
        return (f"expected a variant that this machine can run: {name!r} needs the Dr.Jit "
                f"{backend.name} backend, which is not available here" + (
                    " (no CUDA GPU / driver)" if name.startswith("cuda") else "")
                + f"; use variant={DEFAULT_VARIANT}")
    active = mi.variant()
    if active is not None and active != name:
        return (f"expected the variant already active in this process ({active!r}); cannot "
                f"switch to {name!r}")
    return None


def _activate(name: str | None = None) -> str:
    """Set the Mitsuba variant (``name``, or the default) unless it is already active; no plugins."""
    import mitsuba as mi

    active = mi.variant()
    if name is None:
        name = active if active in SUPPORTED_VARIANTS else DEFAULT_VARIANT
    if name not in SUPPORTED_VARIANTS:
        raise ValueError(f"unsupported Mitsuba variant {name!r}; choose one of {SUPPORTED_VARIANTS}")
    if active is not None and active != name:
        raise VariantError(
            f"Mitsuba variant {active!r} is already active in this process; cannot switch to "
            f"{name!r}. Set the variant once, before any Mitsuba object is created "
            f"(mrpe_dr.render.set_variant({name!r}) at start-up).")
    if active is None:
        if name not in mi.variants():
            raise ValueError(f"this Mitsuba build has no variant {name!r} (available: {mi.variants()})")
        mi.set_variant(name)
    return name


def set_variant(name: str = DEFAULT_VARIANT) -> str:
    """Activate Mitsuba variant ``name`` once and register our plugins for it.

    Calling it again with the active variant is a no-op. Raises :class:`VariantError` if another
    variant is already active (Mitsuba objects of one variant cannot be mixed with another) and
    ``ValueError`` for a variant we do not support or this Mitsuba build lacks.
    """
    name = _activate(name)
    from . import integrator, sensor  # defining the plugin classes needs the active variant

    integrator.register()
    sensor.register()
    return name


def ensure_variant(name: str | None = None) -> str:
    """The active variant, setting ``name`` (or the default) if none is active.

    With ``name`` given and another variant active, raises :class:`VariantError`.
    """
    return set_variant(_activate(name))


# the classes the training and inference loops use (numpy / torch only at import; Mitsuba is
# imported when one is built). The scene helpers are in :mod:`.scene`, whose import sets the
# variant.
from .colors import SurfaceColors  # noqa: E402
from .features import FeatureRenderer  # noqa: E402
