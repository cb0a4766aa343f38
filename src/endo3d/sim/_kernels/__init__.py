"""Numba kernels for the per-pixel hot loops of the simulator (one fused pass instead of many numpy temporaries).

Single-threaded, compiled once and cached on disk. Ray-surface intersections run in float64 with
numpy's semantics for division by zero (``error_model="numpy"``); radiometry is float32 where that
is accurate enough. Loops over image rows are written branch-free where possible so that LLVM
vectorises them; helpers used inside per-pixel loops take scalars only (an array argument costs
reference counting on every call).


The kernels by subject: :mod:`.cast` (ray casting), :mod:`.shade` (light and shading),
:mod:`.sensor` (random numbers, optics, readout, speckle), :mod:`.boards` (calibration boards).
Every name is re-exported here, where the renderer reads them.
"""

from endo3d.sim._kernels.cast import (  # noqa: F401
    CAP_AXIS, CAP_BOUND, CAP_LENGTH, CAP_MID, CAP_P0, CAP_RADIUS, ELL_BOUND, ELL_CENTRE, ELL_INV_RADII,
    ELL_ROT, KIND_CAPSULE, KIND_ELLIPSOID, KIND_LUMEN, KIND_PLANE, KIND_PRE, KIND_STEP, LUMEN_AXIS,
    LUMEN_POINT, LUMEN_RADIUS, N_PARAMS, PLANE_NORMAL, PLANE_POINT, PRE_INDEX, STEP_DIR, STEP_HEIGHT,
    STEP_NORMAL, STEP_POINT, STEP_RAISED, _INF, _NAN, _bumpy_eval, _bumpy_host_eval, _cull_sphere,
    _hit_cylinder, _hit_ellipsoid, _hit_lumen, _hit_step, _plane_t, _radial_quadratic, bumpy_entry, cast_scene)
from endo3d.sim._kernels.shade import (  # noqa: F401
    ShadeColours, ShadeFilms, ShadeHits, ShadeScales, ShadeTexture, _BLOCK, _F32, _FM, _HALF_32, _INV_2PI,
    _LN2_HI_32, _LN2_LO_32, _LOG2E_32, _ONE_32, _POW2_NEG_32, _QUARTER_32, _S11, _S3, _S5, _S7, _S9,
    _TWO_PI_32, _exp_neg32, _grow_box, _zero_rows3, _noise_block, _sin32, _sin_reduced32, _store_box,
    apply_shadows, pattern_light, quantile_valid, render_prepass, render_shade, shadow_rays, solid_noise_fast)
from endo3d.sim._kernels.sensor import (  # noqa: F401
    _EXP1, _GAUSS_BLOCK, _GOLDEN, _LN2, _LOW32, _MANT, _MIX1, _MIX2, _SH27, _SH30, _SH31, _SH32, _SQRT2, _TWO_M32,
    _gauss_scratch, _mix64, _readout, _sin_turns32, add_level, blur_positions, compose_readout, defocus_sigma,
    fill_pupil, gauss_fill, gauss_pairs, multiply_speckle, readout_flat, speckle_from_field)
from endo3d.sim._kernels.boards import (  # noqa: F401
    _sample_points, board_footprint, board_pass, board_shade, sample_mip)
