"""Poses from images with a trained model: dataset -> references -> model -> **poses** -> metrics.

* :mod:`~mrpe_dr.infer.estimator`: :class:`PoseEstimator`, one image and its detections ->
  zoom-in crops -> MRPE (or the PnP baseline) -> poses, with per-stage timings; what
  ``python -m mrpe_dr.eval`` runs on a BOP split;
* :mod:`~mrpe_dr.infer.predict`: ``python -m mrpe_dr.predict``, the same estimator on one image
  without a BOP dataset (JSON / CSV / overlay out), by default with the shipped model.
"""

__all__ = ["PoseEstimator", "solve_pnp", "MAX_BOX_SIZE"]


def __getattr__(name: str):
    # lazy: ``python -m mrpe_dr.predict --help`` and a bad input's error need no torch import
    if name in __all__:
        from . import estimator

        return getattr(estimator, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
