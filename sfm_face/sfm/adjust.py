"""Bundle-adjustment options shared by the mapping, the rig adjustment and the camera refinement."""

from __future__ import annotations

import pycolmap

from sfm_face.config import MapperConfig

NEVER_MULTI_THREADED = 2**31 - 1  # a residual count no adjustment reaches: Ceres stays on one thread


def adjustment_options(config: MapperConfig) -> pycolmap.BundleAdjustmentOptions:
    """A fresh ``pycolmap.BundleAdjustmentOptions`` with our threading rule (``config.single_threaded_adjustment``)."""
    opts = pycolmap.BundleAdjustmentOptions()
    opts.print_summary = False
    if config.single_threaded_adjustment:
        opts.ceres.min_num_residuals_for_cpu_multi_threading = NEVER_MULTI_THREADED
        opts.ceres.solver_options.num_threads = 1
    return opts
