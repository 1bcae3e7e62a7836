/* Fragment stage of the ROOT pass (shaders/draw.py): does the pixel's chord through this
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
 * Emits: frag_color.r = the upload id where the chord has a root; discards elsewhere.
 */

void main()
{
  vec4 l_in = max(v_lambda, 0.0);
  vec4 delta = params.eye.w * l_in - v_lambda_eye;
  vec4 s_face = mix(vec4(1e30), -l_in / delta, lessThan(delta, vec4(0.0)));
  float s_exit = min(min(s_face.x, s_face.y), min(s_face.z, s_face.w));
  float ext = chord_widening(s_exit, delta);
  vec4 b = chord_bernstein(v_s0, v_s1, v_s2, v_s3, v_s4, l_in - ext * delta, l_in + (s_exit + ext) * delta);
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
