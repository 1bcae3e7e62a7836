/* Fragment stage of the root pass (shaders/draw.py): does the pixel's chord through this
 * tetrahedron hold a root of C?  No gl_FragDepth, so the depth test runs first.
 *
 * Receives: from tetra_root_vert.glsl λ_in (on the entry face), flat λ_eye, the 20
 * Bernstein entries and the upload id.
 * The exit: along λ(s) = λ_in + s δ, δ = e.w λ_in - λ_eye (the ray's direction in
 * barycentric coordinates), the first face reached is the smallest s_i = -λ_in,i / δ_i
 * over δ_i < 0; λ_out = λ_in + s_exit δ.  The chord is widened at both ends
 * (chord_widening: a root on a face shared by two tetrahedra is found by both,
 * whatever float32 says); its Bernstein coefficients come from blossoms
 * (tetra_bernstein.glsl): all of one sign, no root; otherwise the monotone-piece
 * bracketing of tetra_roots.glsl decides.
 * Front faces are entries, also on a tet crossing the near plane (the rasteriser
 * clipped away their part before it).  NEAR_FACES (the tets crossing the near plane;
 * shaders/draw.py draws their back faces only): a back face counts only when the ray from it back towards the eye
 * meets the near plane (flat v_near_d: the corners' clip z + w, linear in λ) before
 * the entry face, i.e. the ray starts inside the tet: the chord is then near plane →
 * exit, written at depth 0.  gl_FragDepth (front faces: their own depth).
 * Emits: frag_color.r = the upload id where the chord has a root; discards elsewhere.
 */

void main()
{
  vec4 l_face = max(v_lambda, 0.0);
  vec4 delta = params.eye.w * l_face - v_lambda_eye;
  /* the chord from l_face - back * delta (entry) to l_face + ahead * delta (exit);
   * a face the ray runs along (λ_i changes by no more than rounding: |δ_i| within 1e-6
   * of the largest) would cut it anywhere, so it bounds nothing */
  float ahead, back;
  vec4 adelta = abs(delta);
  float parallel = 1e-6 * max(max(adelta.x, adelta.y), max(adelta.z, adelta.w));
#ifdef NEAR_FACES
  if (!gl_FrontFacing) {
    /* a back face of a tet crossing the near plane: the ray back from this exit meets
     * the near plane (D = 0) before the entry face, so it starts inside the tet; the
     * chord runs from the near plane to here, and depth 0 puts this tet in front of
     * every other one on the ray (only one holds the ray's start) */
    vec4 s_face = mix(vec4(1e30), l_face / delta, greaterThan(delta, vec4(parallel)));
    float s_entry = min(min(s_face.x, s_face.y), min(s_face.z, s_face.w));
    float dD = dot(delta, v_near_d);
    float s_near = (dD > 0.0) ? dot(l_face, v_near_d) / dD : 1e30;
    if (!(s_near < s_entry)) {
      discard; /* the ray enters through a front face, which stands for it */
    }
    ahead = 0.0;
    back = s_near;
    gl_FragDepth = 0.0;
  }
  else
#endif
  {
    /* exits: faces where λ_i falls along the ray */
    vec4 s_face = mix(vec4(1e30), -l_face / delta, lessThan(delta, vec4(-parallel)));
    ahead = min(min(s_face.x, s_face.y), min(s_face.z, s_face.w));
    back = 0.0;
#ifdef NEAR_FACES
    gl_FragDepth = gl_FragCoord.z;
#endif
  }
  float ext = chord_widening(ahead + back, delta);
  vec4 b = chord_bernstein(v_s0, v_s1, v_s2, v_s3, v_s4, l_face - (back + ext) * delta, l_face + (ahead + ext) * delta);
  if (all(greaterThan(b, vec4(0.0))) || all(lessThan(b, vec4(0.0)))) {
    discard;
  }
  float lo, hi;
  bool s_hi;
  if (!bracket_first_root(bernstein_to_power(b), lo, hi, s_hi)) {
    discard;
  }
  frag_color = vec4(float(v_tet), 0.0, 0.0, 1.0);
}
