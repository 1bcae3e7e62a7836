"""Assembly of the ray caster's programs from ``tetra_*.glsl`` with ``GPUShaderCreateInfo``.

All resources are declared here (nothing in the GLSL files), so the sources stay
portable to Blender's Vulkan and Metal back ends:

- push constants ``mvp`` (mat4: object → clip) and ``srgbTarget`` (bool, set by Blender
  when the framebuffer is sRGB): 68 of 128 bytes;
- uniform buffer ``params`` (struct ``TetraParams``, std140, shaders/layout.py);
- samplers ``positions``, ``quadrics``, ``tets``, ``order``, ``bernstein``,
  ``lambda_map`` (shaders/layout.DATA_SAMPLERS: RGBA32F / R32F, 2D layout,
  ``texelFetch``), and in the resolve pass ``ids``, ``gradient_nodes``, ``tet_edges``
  (shaders/layout.RESOLVE_SAMPLERS);
- vertex attribute ``corner_id`` = 4 m + corner for the root pass's faces
  (shaders/batches.face_batch), ``pos`` for the covers of the full-screen passes.

Programs (shaders/draw.py runs them in this order):

- :func:`root_shader` — the root test over the tets' own faces (tetra_root_vert.glsl,
  tetra_root_frag.glsl): smooth λ (4 floats), flat λ of the eye, the 20 Bernstein
  entries and the id (25 floats); ``near_faces`` the variant for the tets crossing the
  near plane;
- :func:`resolve_shader` — over the object's cover: the pixel's ray clipped by the tet
  the root pass kept, the root and the shading (tetra_frag.glsl);
- :func:`composite_shader` — the hits into the bound framebuffer (tetra_composite.glsl).

Each is built on first use and cached (never at import or register time).  The
``make_*`` builders take the fragment source as an argument, for stand-in stages with
the same resources (bench/render.py).
"""

from __future__ import annotations

from pathlib import Path

from .layout import DATA_SAMPLERS, NORMAL_IDS, PARAMS_STRUCT, RESOLVE_SAMPLERS, SHADING_IDS, TEXTURE_WIDTH_LOG2

_HERE = Path(__file__).resolve().parent

_cache: dict[tuple, object] = {}

#: Sources prepended to every ray-casting fragment stage.
FRAGMENT_LIBRARY = ("tetra_common.glsl", "tetra_roots.glsl", "tetra_bernstein.glsl")

#: Barycentric slack of the resolve pass's ray/tet clipping (see tetra_frag.glsl).
RESOLVE_CLIP_EPS = 1e-5
#: Widening of the chord parameter interval [0, 1] to [-ε, 1 + ε] in the root test and
#: in the resolve (larger, so it finds every root the root test found): roots on a face
#: shared by two tetrahedra are found whatever the float32 rounding of each one's chord.
ROOT_T_EPS = 1e-3
RESOLVE_T_EPS = 2e-3
#: The least widening of a chord in barycentric units (tetra_bernstein.glsl
#: ``chord_widening``), for chords too short for the relative one.
ROOT_T_ABS = 1e-5
RESOLVE_T_ABS = 2e-5


def glsl_source(name: str) -> str:
    return (_HERE / name).read_text(encoding="utf-8")


def sources(*names: str) -> str:
    """The concatenated GLSL files ``names``."""
    return "".join(glsl_source(n) for n in names)


def _declare_data(info) -> None:
    """The TetraParams buffer, ``mvp`` and the data samplers (slots 0..5)."""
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

    ``GPUShaderCreateInfo.depth_write`` exists from Blender 4.5.  Before it, the OpenGL
    and Vulkan back ends compile a write of ``gl_FragDepth`` as it stands (no layout
    qualifier: any depth), so the same exact depth is written and only the early-depth
    hint of ``'GREATER'`` is lost."""
    if hasattr(info, "depth_write"):
        info.depth_write(mode)


def _cached(key: tuple, make):
    shader = _cache.get(key)
    if shader is None:
        shader = _cache[key] = make()
    return shader


def root_shader(near_faces: bool = False):
    """The cached program of the root pass (:func:`make_root_shader` with the product's
    fragment stage)."""
    return _cached(("root", bool(near_faces)),
                   lambda: make_root_shader(sources(*FRAGMENT_LIBRARY, "tetra_root_frag.glsl"), near_faces))


def make_root_shader(fragment_source: str, near_faces: bool = False):
    """The root pass over the tetrahedra's faces (tetra_root_vert.glsl, back faces culled
    by the rasteriser) with ``fragment_source``, writing the upload id.  ``near_faces``:
    the variant for the tetrahedra crossing the near plane (NEAR_FACES: a back face
    stands for a ray that starts inside the tet; writes gl_FragDepth)."""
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
    info.vertex_source(sources("tetra_common.glsl", "tetra_bernstein.glsl", "tetra_root_vert.glsl"))
    info.fragment_source(fragment_source)
    return gpu.shader.create_from_info(info)


def resolve_shader(shading: str = "PHONG", normal: str = "SMOOTH"):
    """The cached program of the resolve pass (:func:`make_resolve_shader` with the
    product's fragment stage)."""
    return _cached(("resolve", shading, normal),
                   lambda: make_resolve_shader(sources(*FRAGMENT_LIBRARY, "tetra_frag.glsl"), shading, normal))


def make_resolve_shader(fragment_source: str, shading: str = "PHONG", normal: str = "SMOOTH"):
    """The resolve pass, drawn over the object's cover (shaders/batches.py) with
    ``fragment_source``: for each pixel, the tetrahedron id left by the root pass
    (sampler ``ids``), its chord by ray/tet clipping, the root and the shading
    (``shading`` one of layout.SHADING_IDS; ``normal`` one of layout.NORMAL_IDS: the
    smooth gradient, the exact ∇C or the blended-quadric normal, core/normals.py),
    written as (rgb, hit depth) to the colour target.  Variants are compile-time (a
    software rasteriser pays for every instruction of a shader, taken branch or not)."""
    import gpu

    info = gpu.types.GPUShaderCreateInfo()
    _declare_data(info)
    for slot, name in enumerate(RESOLVE_SAMPLERS, start=len(DATA_SAMPLERS)):
        info.sampler(slot, "FLOAT_2D", name)
    info.define("SHADING", str(SHADING_IDS[shading]))
    info.define("NORMAL_MODE", str(NORMAL_IDS[normal]))
    info.define("CLIP_EPS", repr(float(RESOLVE_CLIP_EPS)))
    info.define("T_EPS", repr(float(RESOLVE_T_EPS)))
    info.define("T_ABS", repr(float(RESOLVE_T_ABS)))
    info.define("FULLSCREEN_Z", "0.9999999")
    info.vertex_in(0, "VEC4", "pos")
    info.fragment_out(0, "VEC4", "frag_color")
    info.vertex_source("#define COMPOSITE_VERTEX\n" + glsl_source("tetra_composite.glsl"))
    info.fragment_source(fragment_source)
    return gpu.shader.create_from_info(info)


def composite_shader(to_framebuffer: bool = False):
    """The cached program writing a hit target (rgb, window depth) into the bound
    framebuffer: colour, gl_FragDepth (tetra_composite.glsl); ``to_framebuffer``
    converts the colour with Blender's sRGB → framebuffer rule."""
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


def clear_cache() -> None:
    """Forget the compiled programs (they are rebuilt on the next draw)."""
    _cache.clear()
