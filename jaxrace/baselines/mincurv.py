"""The minimum-curvature baseline (after Heilmeier et al. 2020): ``jaxrace.min_curvature`` re-exported.

The minimum-curvature line is also the core's first curve (``jaxrace.optimize``), so it lives
in the core (:mod:`jaxrace.min_curvature`, the QP solvers in :mod:`jaxrace.qp_solvers`); the
baselines consume it from there (the core never imports the baselines for it). See
:mod:`jaxrace.min_curvature` for the QP, the linearisations and the sparse solver.
"""
from jaxrace.min_curvature import (DENSE_MAX_KNOTS, LINEARISATIONS, SparseSpline,  # noqa: F401
                                   _conic, _curvature, _quiet_stdout, linearised_curvature,
                                   linearised_curvature_sparse, mincurv, mincurv_offsets,
                                   periodic_spline_operators, periodic_spline_sparse,
                                   sample_uniform_spline, solve_box_qp_sparse,
                                   solve_curvature_qp, solve_curvature_qp_sparse,
                                   sparse_spline, spline_curvature)
from jaxrace.speed_profile import (BaselineResult, Limits, profile_result,  # noqa: F401
                                   resample_closed)

__all__ = ["DENSE_MAX_KNOTS", "LINEARISATIONS", "SparseSpline", "linearised_curvature",
           "linearised_curvature_sparse", "mincurv", "mincurv_offsets", "solve_box_qp_sparse",
           "solve_curvature_qp", "solve_curvature_qp_sparse", "sparse_spline", "spline_curvature"]
