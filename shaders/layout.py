"""The data layout the renderer's programs and the uploads agree on.

Data textures are 2D, :data:`TEXTURE_WIDTH` texels wide (a power of two: the shaders
find element i at texel (i mod width, i div width) with shifts and masks), holding
positions, quadrics, tets, Bernstein forms, barycentric maps and draw orders
(:data:`DATA_SAMPLERS`, shaders/prepare.py) and, for the resolve pass only, the smooth
gradient's nodes and the tets' edges (:data:`RESOLVE_SAMPLERS`); the uniform buffer ``params`` is the std140
struct :data:`PARAMS_STRUCT`, packed by :func:`pack_params`.  Nothing here needs ``gpu``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from ..core.camera import eye_point, inverse, ray_direction_matrix
from .settings import NORMAL_MODE_NUMBERS, NORMAL_MODES, SHADINGS, DisplaySettings

#: Width of the data textures: a power of two (llvmpipe's largest texture is 16384).
TEXTURE_WIDTH_LOG2 = 10
TEXTURE_WIDTH = 1 << TEXTURE_WIDTH_LOG2
#: Largest vertex count whose indices survive the float storage of the tets exactly.
MAX_VERTICES = 1 << 24
#: The data textures every tetrahedron program samples (slots 0..5).
DATA_SAMPLERS = ("positions", "quadrics", "tets", "order", "bernstein", "lambda_map")

#: std140 layout of the uniform buffer; :func:`pack_params` packs the same order.
PARAMS_STRUCT = """
struct TetraParams {
  mat4 model_view;
  mat4 inv_mvp;
  mat4 normal_matrix;
  vec4 color;
  vec4 viewport;
  ivec4 mode;
  ivec4 flags;
  vec4 eye;
  mat4 ray_dir;
};
"""
#: floats in the packed TetraParams (4 mat4 + 5 vec4)
PARAMS_FLOATS = 4 * 16 + 5 * 4

#: Shading ids of params.mode.x (tetra_common.glsl).
SHADING_IDS = {"PHONG": 0, "NORMAL": 1, "FIELD": 2}
#: Normal ids of params.mode.y and of the resolve pass's NORMAL_MODE (tetra_frag.glsl):
#: the numbers the .blend stores.
NORMAL_IDS = dict(NORMAL_MODE_NUMBERS)
#: The resolve pass's own samplers, after DATA_SAMPLERS: the root pass's ids, the nodes
#: of the smooth gradient and each tet's edge nodes (shaders/prepare.py).
RESOLVE_SAMPLERS = ("ids", "gradient_nodes", "tet_edges")


def texture_layout(n: int, width: int = TEXTURE_WIDTH) -> tuple[int, int]:
    """(width, height) of a 2D texture holding n texels, width fixed (a power of two)."""
    n = max(int(n), 1)
    return width, -(-n // width)


def shading_of(settings: DisplaySettings) -> str:
    """The settings' shading, PHONG for an unknown one."""
    return settings.shading if settings.shading in SHADINGS else "PHONG"


def normal_of(settings: DisplaySettings) -> str:
    """The normal the resolve pass computes: the exact ∇C for the FIELD shading (|∇C|
    is what it shows), else the settings' normal mode (the default for an unknown one)."""
    if shading_of(settings) == "FIELD":
        return "GRADIENT"
    return settings.normal_mode if settings.normal_mode in NORMAL_MODES else DisplaySettings.normal_mode


def pack_params(
    model_view: NDArray, mvp: NDArray, settings: DisplaySettings, viewport: Sequence[float], to_fb: bool,
    perspective: bool,
) -> NDArray[np.float32]:
    """TetraParams (:data:`PARAMS_STRUCT`) as std140 float32 (mat4 column-major);
    ``eye`` = core.camera.eye_point, ``ray_dir`` = core.camera.ray_direction_matrix."""
    normal = np.eye(4)
    normal[:3, :3] = inverse(model_view)[:3, :3].T  # model_view is affine
    mode = np.array(
        [SHADING_IDS[shading_of(settings)], NORMAL_IDS[normal_of(settings)],
         max(int(settings.bisection_iterations), 0), max(int(settings.newton_iterations), 0)],
        dtype=np.int32,
    )
    flags = np.array([int(to_fb), int(perspective), 0, 0], dtype=np.int32)
    floats = np.concatenate([
        model_view.T.ravel(), inverse(mvp).T.ravel(), normal.T.ravel(),
        np.asarray(settings.color, dtype=np.float64).ravel()[:4], np.asarray(viewport, dtype=np.float64)[:4],
    ]).astype(np.float32)
    eye = eye_point(model_view, perspective).astype(np.float32)
    ray_dir = np.eye(4)
    ray_dir[:3, :3] = ray_direction_matrix(mvp)
    out = np.concatenate([floats, mode.view(np.float32), flags.view(np.float32), eye, ray_dir.T.ravel().astype(np.float32)])
    assert out.size == PARAMS_FLOATS
    return out
