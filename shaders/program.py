"""Assembly of the ray-casting program from ``tetra_*.glsl`` with ``GPUShaderCreateInfo``.

All resources are declared here (nothing in the GLSL files), so the sources stay
portable to Blender's Vulkan and Metal back ends:

- push constants ``mvp`` (mat4: object → clip) and ``srgbTarget`` (bool, set by Blender
  when the framebuffer is sRGB): 68 of 128 bytes;
- uniform buffer ``params`` (struct ``TetraParams``, std140, see :data:`PARAMS_STRUCT`);
- samplers :data:`DATA_SAMPLERS` ``positions``, ``quadrics``, ``tets``, ``order``,
  ``bernstein``, ``lambda_map`` (RGBA32F / R32F, 2D layout, ``texelFetch``;
  shaders/gpu_data.py);
- vertex attribute ``corner_id``: 8 m + slot for the seed's projected triangles (m the
  position in the draw order, slot 0..4: the centre corner and the silhouette ring; an
  index buffer makes the four triangles), 4 m + corner for the root pass's faces.

Programs:

- :func:`tetra_shader` — the seed's pipeline: the projected-tetrahedra vertex stage
  (tetra_vert.glsl) and the chord-cubic fragment stage (tetra_frag.glsl).  Varyings:
  p_in, Q_in (13 floats), k p_out, k Q_out, k with k = w_in / w_out (14 floats; the
  exact no_perspective quotient in perspective-correct form, see tetra_vert.glsl), R_x,
  R_y, R_z of the exact gradient flat (30 floats), tetrahedron id and case flat.  Two
  geometry variants: the default draws the projected tetrahedra; ``NEAR_PASS`` those
  crossing the near plane (fragment-side ray/tet clipping).  Stages: ``DIRECT`` (shade
  and write gl_FragDepth into the bound framebuffer: the single-pass path and the debug
  view, with the NEAR_PASS variant for the tets crossing the near plane), ``ROOT`` (root
  test only, over the projected triangles: ``draw.FACE_ROOT = False``).
- :func:`root_shader` — the early-depth scheme's root pass over the tets' own faces
  (tetra_root_vert.glsl, tetra_root_frag.glsl): smooth λ (4 floats), flat λ of the eye,
  the 20 Bernstein entries and the id (25 floats).
- :func:`resolve_shader` (over the object's cover: the pixel's ray clipped by the tet
  the root pass kept) and :func:`composite_shader` (hits → the bound framebuffer), both
  drawing a :func:`cover_batch`.

The shader is built on first use and cached (never at import or register time).
"""

from __future__ import annotations

from pathlib import Path

from ..core.projection import TET_FACES_OUTWARD

_HERE = Path(__file__).resolve().parent

#: std140 layout of the uniform buffer; the Python side packs the same order
#: (shaders/draw.py ``_pack_params``).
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
SHADING_IDS = {"PHONG": 0, "NORMAL": 1, "FIELD": 2, "DEBUG": 3}
NORMAL_IDS = {"GRADIENT": 0, "BLENDED": 1}

_cache: dict[str, object] = {}


def glsl_source(name: str) -> str:
    return (_HERE / name).read_text(encoding="utf-8")


#: The data textures every tetrahedron program declares (shaders/gpu_data.py).
DATA_SAMPLERS = ("positions", "quadrics", "tets", "order", "bernstein", "lambda_map")


def _declare_data(info) -> None:
    """The TetraParams buffer, ``mvp`` and the data samplers (slots 0..4)."""
    from .gpu_data import TEXTURE_WIDTH_LOG2

    info.typedef_source(PARAMS_STRUCT)
    info.push_constant("MAT4", "mvp")
    info.push_constant("BOOL", "srgbTarget")  # set by Blender on bind (sRGB targets)
    info.uniform_buf(0, "TetraParams", "params")
    for slot, name in enumerate(DATA_SAMPLERS):
        info.sampler(slot, "FLOAT_2D", name)
    info.define("TEXTURE_WIDTH_LOG2", str(TEXTURE_WIDTH_LOG2))


def declare_depth_write(info, mode: str) -> None:
    """Declare that the fragment stage writes ``gl_FragDepth``, ``mode`` being the
    conservative-depth promise (``'ANY'``, ``'GREATER'``, ...).

    ``GPUShaderCreateInfo.depth_write`` exists from Blender 4.4.  Before it, the OpenGL
    and Vulkan back ends compile a write of ``gl_FragDepth`` as it stands (no layout
    qualifier: any depth), so the same exact depth is written and only the early-depth
    hint of ``'GREATER'`` is lost."""
    if hasattr(info, "depth_write"):
        info.depth_write(mode)


def _sources(*names: str) -> str:
    return "".join(glsl_source(n) for n in names)


#: Sources prepended to every ray-casting fragment stage.
FRAGMENT_LIBRARY = ("tetra_common.glsl", "tetra_srgb.glsl", "tetra_roots.glsl", "tetra_bernstein.glsl")


STAGES = ("DIRECT", "ROOT")


def tetra_shader(
    near_pass: bool = False, shading: str = "PHONG", exact_normal: bool = True, to_framebuffer: bool = False,
    stage: str = "DIRECT",
):
    """The cached GPUShader variant of the TetraQuad ray caster (built on first call).

    ``near_pass`` selects the variant for tetrahedra crossing the near plane (ray/tet
    clipping in the fragment stage); ``shading`` one of :data:`SHADING_IDS`;
    ``exact_normal`` the exact gradient of C rather than the blended-quadric normal;
    ``to_framebuffer`` converts the colour with Blender's sRGB → framebuffer rule;
    ``stage`` one of :data:`STAGES`.  Variants are compile-time (llvmpipe pays for every
    instruction of a shader, taken branch or not).  The vertex stage is the same source
    in every stage, so the rasterised depth is the same bit for bit."""
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}")
    key = ("tetra", bool(near_pass), shading, bool(exact_normal), bool(to_framebuffer), stage)
    shader = _cache.get(key)
    if shader is None:
        shader = _build(bool(near_pass), SHADING_IDS[shading], bool(exact_normal), bool(to_framebuffer), stage)
        _cache[key] = shader
    return shader


def _build(near_pass: bool, shading: int, exact_normal: bool, to_framebuffer: bool, stage: str = "DIRECT"):
    import gpu

    from ..core.projection import AREA_EPSILON

    iface = gpu.types.GPUStageInterfaceInfo("tetraquad_interface")
    iface.smooth("VEC3", "v_p_in")
    iface.smooth("VEC4", "v_q_in_0")
    iface.smooth("VEC4", "v_q_in_1")
    iface.smooth("VEC2", "v_q_in_2")
    iface.smooth("VEC3", "v_p_out_k")
    iface.smooth("VEC4", "v_q_out_0")
    iface.smooth("VEC4", "v_q_out_1")
    iface.smooth("VEC2", "v_q_out_2")
    iface.smooth("FLOAT", "v_k_out")
    if exact_normal and not near_pass:
        for d in "xyz":
            iface.flat("VEC4", f"v_r{d}_0")
            iface.flat("VEC4", f"v_r{d}_1")
            iface.flat("VEC2", f"v_r{d}_2")
    iface.flat("INT", "v_tet")
    iface.flat("INT", "v_case")

    info = gpu.types.GPUShaderCreateInfo()
    _declare_data(info)
    info.define("AREA_EPSILON", repr(float(AREA_EPSILON)))
    info.define("SHADING", str(shading))
    info.define("EXACT_NORMAL", "1" if exact_normal else "0")
    info.define("TO_FRAMEBUFFER", "1" if to_framebuffer else "0")
    if near_pass:
        info.define("NEAR_PASS")
    root = stage == "ROOT"
    write_depth = stage == "DIRECT"
    info.define("ROOT_PASS", "1" if root else "0")
    info.define("RESOLVE_PASS", "0")
    info.define("CLIP_EPS", "0.0")
    info.define("WIDEN_CHORD", "1" if root else "0")
    info.define("T_EPS", repr(float(ROOT_T_EPS)))
    info.define("TO_TARGET", "0")
    info.define("WRITE_DEPTH", "1" if write_depth else "0")
    info.define("SLOTS_LOG2", str(SLOTS_LOG2))
    info.vertex_in(0, "INT", "corner_id")
    info.vertex_out(iface)
    info.fragment_out(0, "VEC4", "frag_color")
    if write_depth:
        declare_depth_write(info, "GREATER")
    info.vertex_source(_sources("tetra_common.glsl", "tetra_vert.glsl"))
    info.fragment_source(_sources(*FRAGMENT_LIBRARY, "tetra_frag.glsl"))
    return gpu.shader.create_from_info(info)


def root_shader(near_faces: bool = False):
    """The cached program of the ROOT pass (shaders/draw.py): the tetrahedra's faces
    (tetra_root_vert.glsl, back faces culled by the rasteriser) and the root test on
    the tetrahedron's Bernstein form (tetra_root_frag.glsl), writing the upload id.
    ``near_faces``: the variant for the tetrahedra crossing the near plane (NEAR_FACES:
    a back face stands for a ray that starts inside the tet; writes gl_FragDepth)."""
    key = ("root", bool(near_faces))
    shader = _cache.get(key)
    if shader is None:
        import gpu

        iface = gpu.types.GPUStageInterfaceInfo("tetraquad_root_near_interface" if near_faces else "tetraquad_root_interface")
        iface.smooth("VEC4", "v_lambda")
        iface.flat("VEC4", "v_lambda_eye")
        for n in range(5):
            iface.flat("VEC4", f"v_s{n}")
        iface.flat("INT", "v_tet")
        if near_faces:
            iface.flat("VEC4", "v_near_d")
        info = gpu.types.GPUShaderCreateInfo()
        _declare_data(info)
        info.define("T_EPS", repr(float(ROOT_T_EPS)))
        info.define("T_ABS", repr(float(ROOT_T_ABS)))
        if near_faces:
            info.define("NEAR_FACES")
            declare_depth_write(info, "ANY")
        info.vertex_in(0, "INT", "corner_id")
        info.vertex_out(iface)
        info.fragment_out(0, "VEC4", "frag_color")
        info.vertex_source(_sources("tetra_common.glsl", "tetra_bernstein.glsl", "tetra_root_vert.glsl"))
        info.fragment_source(_sources(*FRAGMENT_LIBRARY, "tetra_root_frag.glsl"))
        shader = _cache[key] = gpu.shader.create_from_info(info)
    return shader


#: The four triangles of a projected tetrahedron over its 5 corner slots (0 = centre,
#: 1..4 = silhouette ring): indexed, so the vertex stage shades each slot once.
CORNER_TRIANGLES = ((0, 1, 2), (0, 2, 3), (0, 3, 4), (0, 4, 1))
#: Corner ids per tetrahedron (a power of two: id = 8 m + slot, no integer division).
SLOTS_LOG2 = 3


def corner_batch(n_tets: int):
    """Indexed batch of at least ``n_tets`` tetrahedra, shared by every TetraQuad: vertex
    attribute ``corner_id`` = 8 m + slot (m = position in the ``tets`` texture, slot
    0..4), triangles :data:`CORNER_TRIANGLES` of each m.  One non-instanced draw of
    ``12 n`` indices (``draw_range``): llvmpipe shades each referenced corner once and
    pays no per-instance overhead.  Grown by powers of two."""
    batch, capacity = _cache.get("corners", (None, 0))
    if batch is None or capacity < n_tets:
        import numpy as np
        import gpu

        capacity = max(1024, 1 << int(np.ceil(np.log2(max(n_tets, 1)))))
        fmt = gpu.types.GPUVertFormat()
        fmt.attr_add(id="corner_id", comp_type="I32", len=1, fetch_mode="INT")
        vbo = gpu.types.GPUVertBuf(fmt, capacity << SLOTS_LOG2)
        vbo.attr_fill("corner_id", np.arange(capacity << SLOTS_LOG2, dtype=np.int32))
        tris = (np.arange(capacity, dtype=np.int32)[:, None, None] << SLOTS_LOG2) + np.array(CORNER_TRIANGLES, dtype=np.int32)
        ibo = gpu.types.GPUIndexBuf(type="TRIS", seq=tris.reshape(-1, 3))
        batch = gpu.types.GPUBatch(type="TRIS", buf=vbo, elem=ibo)
        _cache["corners"] = (batch, capacity)
    return batch


def face_batch(n_tets: int):
    """Indexed batch of at least ``n_tets`` tetrahedra for the ROOT pass: attribute
    ``corner_id`` = 4 m + c, the faces TET_FACES_OUTWARD (core.projection) of each m
    (4 vertex invocations per tetrahedron).  Grown by powers of two."""
    batch, capacity = _cache.get("faces", (None, 0))
    if batch is None or capacity < n_tets:
        import numpy as np
        import gpu

        capacity = max(1024, 1 << int(np.ceil(np.log2(max(n_tets, 1)))))
        fmt = gpu.types.GPUVertFormat()
        fmt.attr_add(id="corner_id", comp_type="I32", len=1, fetch_mode="INT")
        vbo = gpu.types.GPUVertBuf(fmt, 4 * capacity)
        vbo.attr_fill("corner_id", np.arange(4 * capacity, dtype=np.int32))
        tris = 4 * np.arange(capacity, dtype=np.int32)[:, None, None] + np.array(TET_FACES_OUTWARD, dtype=np.int32)
        ibo = gpu.types.GPUIndexBuf(type="TRIS", seq=tris.reshape(-1, 3))
        batch = gpu.types.GPUBatch(type="TRIS", buf=vbo, elem=ibo)
        _cache["faces"] = (batch, capacity)
    return batch


def composite_shader(to_framebuffer: bool = False):
    """The cached program writing a hit target (rgb, window depth) into the bound
    framebuffer: colour, gl_FragDepth (tetra_composite.glsl)."""
    key = ("composite", bool(to_framebuffer))
    shader = _cache.get(key)
    if shader is None:
        import gpu

        info = gpu.types.GPUShaderCreateInfo()
        info.push_constant("MAT4", "mvp")
        info.push_constant("VEC2", "offset")
        info.push_constant("FLOAT", "alpha")
        info.push_constant("BOOL", "srgbTarget")
        info.push_constant("INT", "check_ids")
        info.sampler(0, "FLOAT_2D", "hits")
        info.sampler(1, "FLOAT_2D", "ids")
        info.define("TO_FRAMEBUFFER", "1" if to_framebuffer else "0")
        info.define("RESOLVE_PASS", "0")
        info.define("FULLSCREEN_Z", "0.0")
        info.vertex_in(0, "VEC4", "pos")
        info.fragment_out(0, "VEC4", "frag_color")
        declare_depth_write(info, "ANY")
        src = glsl_source("tetra_composite.glsl")
        info.vertex_source("#define COMPOSITE_VERTEX\n" + src)
        info.fragment_source(glsl_source("tetra_srgb.glsl") + src)
        shader = gpu.shader.create_from_info(info)
        _cache[key] = shader
    return shader


#: Barycentric slack of the resolve pass's ray/tet clipping (see tetra_frag.glsl).
RESOLVE_CLIP_EPS = 1e-5
#: Widening of the chord parameter interval [0, 1] to [-ε, 1 + ε] in the root test
#: (ROOT stage) and in the resolve (larger, so it finds every root the root test found):
#: roots on a face shared by two tetrahedra are found whatever the float32 rounding of
#: each one's chord (tetra_frag.glsl ``widen_chord``).
ROOT_T_EPS = 1e-3
RESOLVE_T_EPS = 2e-3
#: The least widening of a chord in barycentric units (tetra_bernstein.glsl
#: ``chord_widening``), for chords too short for the relative one.
ROOT_T_ABS = 1e-5
RESOLVE_T_ABS = 2e-5


def resolve_shader(shading: str = "PHONG", exact_normal: bool = True):
    """The cached program of the early-depth scheme's second pass, drawn over the
    object's cover (:func:`cover_batch`): for each pixel, the tetrahedron id left by the
    ROOT pass (sampler ``ids``), its chord by ray/tet clipping, the root and the shading,
    written as (rgb, hit depth) to the colour target."""
    key = ("resolve", shading, bool(exact_normal))
    shader = _cache.get(key)
    if shader is None:
        import gpu

        info = gpu.types.GPUShaderCreateInfo()
        _declare_data(info)
        info.sampler(len(DATA_SAMPLERS), "FLOAT_2D", "ids")
        info.define("SHADING", str(SHADING_IDS[shading]))
        info.define("EXACT_NORMAL", "1" if exact_normal else "0")
        info.define("TO_FRAMEBUFFER", "0")
        info.define("ROOT_PASS", "0")
        info.define("RESOLVE_PASS", "1")
        info.define("CLIP_EPS", repr(float(RESOLVE_CLIP_EPS)))
        info.define("WIDEN_CHORD", "1")
        info.define("T_EPS", repr(float(RESOLVE_T_EPS)))
        info.define("T_ABS", repr(float(RESOLVE_T_ABS)))
        info.define("TO_TARGET", "1")
        info.define("WRITE_DEPTH", "0")
        info.define("FULLSCREEN_Z", "0.9999999")
        info.vertex_in(0, "VEC4", "pos")
        info.fragment_out(0, "VEC4", "frag_color")
        info.vertex_source("#define COMPOSITE_VERTEX\n" + glsl_source("tetra_composite.glsl"))
        info.fragment_source(_sources(*FRAGMENT_LIBRARY, "tetra_frag.glsl"))
        shader = gpu.shader.create_from_info(info)
        _cache[key] = shader
    return shader


def cover_batch(vertices, triangles=None):
    """GPUBatch of a cover of the screen passes (tetra_composite.glsl): attribute ``pos``
    = homogeneous object-space points (K, 4) (or (K, 3), w = 1), indexed ``triangles``
    (F, 3), or two triangles over four points in order when ``triangles`` is None."""
    import numpy as np
    import gpu

    v = np.asarray(vertices, dtype=np.float64)
    if v.shape[1] == 3:
        v = np.concatenate([v, np.ones((len(v), 1))], axis=1)
    fmt = gpu.types.GPUVertFormat()
    fmt.attr_add(id="pos", comp_type="F32", len=4, fetch_mode="FLOAT")
    vbo = gpu.types.GPUVertBuf(fmt, len(v))
    vbo.attr_fill("pos", v.astype(np.float32))
    tris = np.array([[0, 1, 2], [0, 2, 3]]) if triangles is None else np.asarray(triangles)
    ibo = gpu.types.GPUIndexBuf(type="TRIS", seq=tris.astype(np.int32))
    return gpu.types.GPUBatch(type="TRIS", buf=vbo, elem=ibo)


#: A quad beyond the viewport's edges in NDC (x, y; z = 0): the cover of the screen
#: passes when the object crosses the near plane, unprojected per frame.
SCREEN_QUAD_NDC = ((-2.0, -2.0), (2.0, -2.0), (2.0, 2.0), (-2.0, 2.0))


def clear_cache() -> None:
    """Forget the compiled program and batch (they are rebuilt on the next draw)."""
    _cache.clear()
