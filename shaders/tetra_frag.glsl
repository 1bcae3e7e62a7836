/* Fragment stage: the chord cubic and its first root (brief §2.4-2.5).
 *
 * Receives: from tetra_vert.glsl p_in, Q_in, k p_out, k Q_out and k = w_in / w_out
 * (all perspective-correct; p_out = (k p_out) / k is exact, see tetra_vert.glsl), the
 * flat tetrahedron id and case; for
 * CASE_NEAR rectangles the chord is found here by clipping the pixel's ray (near plane
 * to far plane, from params.inv_mvp) against the tetrahedron's barycentric coordinates.
 * Along p(t) = t p_in + (1 - t) p_out, Q(t) = t Q_in + (1 - t) Q_out, solves
 * F(t) = p̂(t) Q(t) p̂(t)ᵀ = 0 for the largest root in [0, 1] (t = 1 is the entry, so
 * the largest root is the one nearest the viewer): the critical points of F split
 * [0, 1] into monotone pieces, searched from t = 1 down; the first piece with a sign
 * change is bisected (params.mode.z steps), then refined by Newton (params.mode.w).
 * Emits: frag_color (Phong with a headlight / normal / field heat map; through
 * srgb_to_framebuffer_space when params.flags.x), gl_FragDepth of the hit
 * point; discards where F has no root.
 */

float cubic(vec4 F, float t)
{
  return F.x + t * (F.y + t * (F.z + t * F.w));
}

float cubic_slope(vec4 F, float t)
{
  return F.y + t * (2.0 * F.z + t * 3.0 * F.w);
}

/* Largest root of F in [0, 1] with a sign change, or -1. */
float first_root(vec4 F, int bisections, int newtons)
{
  /* Bernstein coefficients on [0, 1]: all of one sign -> no root */
  vec4 B = vec4(F.x, F.x + F.y / 3.0, F.x + (2.0 * F.y + F.z) / 3.0, F.x + F.y + F.z + F.w);
  if (all(greaterThan(B, vec4(0.0))) || all(lessThan(B, vec4(0.0)))) {
    return -1.0;
  }
  /* critical points: F'(t) = F1 + 2 F2 t + 3 F3 t^2 */
  float qa = 3.0 * F.w, qb = 2.0 * F.z, qc = F.y;
  float r_hi = 2.0, r_lo = 2.0; /* outside (0, 1) = absent */
  float scale = max(max(abs(qa), abs(qb)), abs(qc));
  if (abs(qa) > 1e-7 * scale) {
    float disc = qb * qb - 4.0 * qa * qc;
    if (disc > 0.0) {
      float sq = sqrt(disc);
      float q = -0.5 * (qb + (qb >= 0.0 ? sq : -sq));
      float x1 = q / qa;
      float x2 = (q != 0.0) ? qc / q : x1;
      r_hi = max(x1, x2);
      r_lo = min(x1, x2);
    }
  }
  else if (abs(qb) > 0.0) {
    r_hi = -qc / qb;
  }
  float knots[4];
  int nk = 0;
  knots[nk++] = 1.0;
  if (r_hi > 0.0 && r_hi < 1.0) {
    knots[nk++] = r_hi;
  }
  if (r_lo > 0.0 && r_lo < 1.0 && r_lo < r_hi) {
    knots[nk++] = r_lo;
  }
  knots[nk++] = 0.0;

  float hi = 1.0, lo = 0.0, f_hi = cubic(F, 1.0), f_lo = 0.0;
  bool found = false;
  for (int i = 0; i + 1 < nk; i++) {
    hi = knots[i];
    lo = knots[i + 1];
    f_hi = cubic(F, hi);
    f_lo = cubic(F, lo);
    if (f_hi == 0.0) {
      return hi;
    }
    if ((f_hi < 0.0) != (f_lo < 0.0) || f_lo == 0.0) {
      found = true;
      break;
    }
  }
  if (!found) {
    return -1.0;
  }
  for (int i = 0; i < bisections; i++) {
    float mid = 0.5 * (lo + hi);
    float f_mid = cubic(F, mid);
    if ((f_mid < 0.0) == (f_hi < 0.0)) {
      hi = mid;
      f_hi = f_mid;
    }
    else {
      lo = mid;
      f_lo = f_mid;
    }
  }
  /* start from the secant point of the bracket, then Newton, kept in the bracket */
  float t = (f_lo != f_hi) ? lo + (hi - lo) * f_lo / (f_lo - f_hi) : 0.5 * (lo + hi);
  t = clamp(t, lo, hi);
  for (int i = 0; i < newtons; i++) {
    float slope = cubic_slope(F, t);
    if (slope == 0.0) {
      break;
    }
    t = clamp(t - cubic(F, t) / slope, lo, hi);
  }
  return t;
}

/* Vertices, quadrics and inverse edge matrix of tetrahedron m. */
void fetch_tet_data(int m, out vec3 V[4], out mat4 Q[4], out mat3 Einv)
{
  ivec4 vid = fetch_tet(m);
  for (int i = 0; i < 4; i++) {
    V[i] = fetch_position(vid[i]);
    vec4 k0, k1;
    vec2 k2;
    fetch_quadric(vid[i], k0, k1, k2);
    Q[i] = unpack_quadric(k0, k1, k2);
  }
  Einv = inverse(mat3(V[1] - V[0], V[2] - V[0], V[3] - V[0]));
}

vec4 barycentric(vec3 p, vec3 V0, mat3 Einv)
{
  vec3 l = Einv * (p - V0);
  return vec4(1.0 - l.x - l.y - l.z, l);
}

vec3 heat(float x)
{
  x = clamp(x, 0.0, 1.0);
  return clamp(vec3(1.5 - abs(4.0 * x - 3.0), 1.5 - abs(4.0 * x - 2.0), 1.5 - abs(4.0 * x - 1.0)),
               0.0,
               1.0);
}

void main()
{
  int shading = params.mode.x;
  if (shading == SHADING_DEBUG) {
    frag_color = vec4(float(v_case), float(v_tet), 0.0, 1.0);
    gl_FragDepth = gl_FragCoord.z;
    return;
  }

  vec3 p_in, p_out;
  mat4 Q_in, Q_out;
  bool have_tet = false;
  vec3 V[4];
  mat4 Qv[4];
  mat3 Einv;
  if (v_case == CASE_NEAR) {
    /* the pixel's ray from the near plane to the far plane, clipped by the tet */
    vec2 ndc = (gl_FragCoord.xy - params.viewport.xy) / params.viewport.zw * 2.0 - 1.0;
    vec4 h0 = params.inv_mvp * vec4(ndc, -1.0, 1.0);
    vec4 h1 = params.inv_mvp * vec4(ndc, 1.0, 1.0);
    vec3 r0 = h0.xyz / h0.w, r1 = h1.xyz / h1.w;
    fetch_tet_data(v_tet, V, Qv, Einv);
    have_tet = true;
    vec4 l0 = barycentric(r0, V[0], Einv);
    vec4 l1 = barycentric(r1, V[0], Einv);
    float s_enter = 0.0, s_exit = 1.0;
    for (int i = 0; i < 4; i++) {
      float dl = l1[i] - l0[i];
      if (dl > 0.0) {
        s_enter = max(s_enter, -l0[i] / dl);
      }
      else if (dl < 0.0) {
        s_exit = min(s_exit, -l0[i] / dl);
      }
      else if (l0[i] < 0.0) {
        discard;
      }
    }
    if (!(s_enter < s_exit)) {
      discard;
    }
    vec4 w_in = clamp(mix(l0, l1, s_enter), 0.0, 1.0);
    vec4 w_out = clamp(mix(l0, l1, s_exit), 0.0, 1.0);
    w_in /= dot(w_in, vec4(1.0));
    w_out /= dot(w_out, vec4(1.0));
    p_in = mix(r0, r1, s_enter);
    p_out = mix(r0, r1, s_exit);
    Q_in = w_in[0] * Qv[0] + w_in[1] * Qv[1] + w_in[2] * Qv[2] + w_in[3] * Qv[3];
    Q_out = w_out[0] * Qv[0] + w_out[1] * Qv[1] + w_out[2] * Qv[2] + w_out[3] * Qv[3];
  }
  else {
    p_in = v_p_in;
    Q_in = unpack_quadric(v_q_in_0, v_q_in_1, v_q_in_2);
    float w_out = 1.0 / v_k_out;
    p_out = v_p_out_k * w_out;
    Q_out = unpack_quadric(v_q_out_0 * w_out, v_q_out_1 * w_out, v_q_out_2 * w_out);
  }

  /* chord cubic (core/quadric.chord_cubic): a = p̂_in, b = p̂_out, d = a - b, D = A - B */
  vec4 a = vec4(p_in, 1.0), b = vec4(p_out, 1.0);
  vec4 d = a - b;
  mat4 D = Q_in - Q_out;
  vec4 Bb = Q_out * b, Db = D * b;
  vec4 F = vec4(dot(b, Bb),
                2.0 * dot(d, Bb) + dot(b, Db),
                dot(d, Q_out * d) + 2.0 * dot(d, Db),
                dot(d, D * d));
  float t = first_root(F, params.mode.z, params.mode.w);
  if (t < 0.0) {
    discard;
  }
  vec3 p = mix(p_out, p_in, t);
  vec4 clip = mvp * vec4(p, 1.0);
  float depth = 0.5 * clip.z / clip.w + 0.5;
  if (depth > 1.0) {
    discard;
  }
  gl_FragDepth = max(depth, gl_FragCoord.z);

  /* normal: blended quadric 2 Q(p)[0:3,:] p̂, or the exact gradient of C, which adds
   * Σ_i (p̂ Q_i p̂ᵀ) ∇λ_i (∇λ_i = rows of the inverse edge matrix) */
  vec4 ph = vec4(p, 1.0);
  mat4 Qp = t * Q_in + (1.0 - t) * Q_out;
  vec3 grad = 2.0 * (Qp * ph).xyz;
  if (params.mode.y == 0 || shading == SHADING_FIELD) {
    if (!have_tet) {
      fetch_tet_data(v_tet, V, Qv, Einv);
    }
    vec4 vals = vec4(dot(ph, Qv[0] * ph), dot(ph, Qv[1] * ph), dot(ph, Qv[2] * ph), dot(ph, Qv[3] * ph));
    vec3 exact = grad + transpose(Einv) * (vals.yzw - vals.x);
    if (params.mode.y == 0) {
      grad = exact;
    }
    if (shading == SHADING_FIELD) {
      grad = exact;
    }
  }
  vec3 n = normalize(mat3(params.normal_matrix) * grad);
  vec3 eye_pos = (params.model_view * ph).xyz;
  vec3 to_eye = (params.flags.y != 0) ? normalize(-eye_pos) : vec3(0.0, 0.0, 1.0);
  if (dot(n, to_eye) < 0.0) {
    n = -n; /* seen from inside: light the side facing the viewer */
  }

  vec3 rgb;
  if (shading == SHADING_NORMAL) {
    rgb = 0.5 * n + 0.5;
  }
  else {
    vec3 base = params.color.rgb;
    if (shading == SHADING_FIELD) {
      /* |∇C| - 1 (C as a signed distance): blue below, green at 1, red above */
      base = heat(0.5 + 0.5 * (length(grad) - 1.0));
    }
    /* Phong, headlight: the light sits at the eye */
    float diffuse = max(dot(n, to_eye), 0.0);
    vec3 half_vec = to_eye; /* light direction = view direction */
    float specular = pow(max(dot(n, half_vec), 0.0), 48.0);
    rgb = base * (0.18 + 0.82 * diffuse) + vec3(0.25 * specular);
  }
  vec4 color = vec4(clamp(rgb, 0.0, 1.0), params.color.a);
  if (params.flags.x != 0) {
    color = srgb_to_framebuffer_space(color);
  }
  frag_color = color;
}
