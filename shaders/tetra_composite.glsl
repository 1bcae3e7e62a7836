/* Composite pass of the ray caster (shaders/draw.py).
 *
 * Receives: sampler `hits` (RGBA32F, the size of the viewport: rgb = shaded colour of
 * the first hit, a = its window depth, 1 where nothing was hit; written only where the
 * root pass left a tetrahedron, unless cleared first, see `check_ids`), sampler `ids`
 * (the root pass's tetrahedron per pixel, -1 for none), push constants `check_ids`
 * (1: `hits` is valid only where ids >= 0; 0: it was cleared), `mvp` (object -> clip),
 * `offset` (the viewport's lower-left corner in the bound framebuffer), `alpha` (the
 * display colour's alpha) and Blender's `srgbTarget`; the vertex attribute `pos`, a
 * homogeneous object-space corner of the cover (core/hull.covering_hull: a convex
 * mesh around the drawn tetrahedra, drawn with one side culled, so each pixel of its
 * projection once; or, when the object crosses the near plane, the unprojection of a
 * quad over the whole viewport).
 * Emits: frag_color and gl_FragDepth of the hit; discards empty pixels, so the depth
 * test (LESS_EQUAL) against the scene decides what is in front.
 * Its vertex stage (COMPOSITE_VERTEX: the cover at FULLSCREEN_Z) also serves the
 * resolve pass (tetra_frag.glsl), at FULLSCREEN_Z just inside the far plane (z = w is
 * clipped) with depth test GREATER, so pixels without a tetrahedron are rejected before
 * the fragment stage.
 */

#ifdef COMPOSITE_VERTEX
void main()
{
  vec4 clip = mvp * pos;
  gl_Position = vec4(clip.xy, FULLSCREEN_Z * clip.w, clip.w);
}
#else
void main()
{
  ivec2 texel = ivec2(gl_FragCoord.xy - offset);
  vec4 h = texelFetch(hits, texel, 0);
  if (!(h.a < 1.0) || (check_ids != 0 && texelFetch(ids, texel, 0).r < 0.0)) {
    discard;
  }
  gl_FragDepth = h.a;
  frag_color = vec4(h.rgb, alpha);
#  if TO_FRAMEBUFFER
  frag_color = srgb_to_framebuffer_space(frag_color);
#  endif
}
#endif
