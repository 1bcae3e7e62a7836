/* Fragment stage: the chord cubic and its first root (brief §2.4-2.5).
 *
 * Receives: from tetra_vert.glsl p_in, Q_in, k p_out, k Q_out and k = w_in / w_out
 * (all perspective-correct; p_out = (k p_out) / k is exact, see tetra_vert.glsl), the
 * flat tetrahedron id and case, and the flat R_x, R_y, R_z = Σ_i (∂λ_i/∂x_d) Q_i of the
 * exact gradient.  Compiled with NEAR_PASS (tetrahedra crossing the near plane) or
 * RESOLVE_PASS (full screen, the tet of the `ids` target) the chord is found here
 * instead (CLIPPED_RAY), by clipping the pixel's ray (near plane to far plane, from
 * params.inv_mvp) against the tetrahedron's barycentric coordinates, and the cubic and
 * the exact gradient come from the tet's Bernstein form (tetra_bernstein.glsl), as in
 * the root pass; the hit point is placed from its barycentric coordinates.
 * Along p(t) = t p_in + (1 - t) p_out, Q(t) = t Q_in + (1 - t) Q_out, solves
 * F(t) = p̂(t) Q(t) p̂(t)ᵀ = 0 (tetra_roots.glsl) for the largest root in [0, 1]
 * (t = 1 is the entry, so the largest root is the one nearest the viewer): the
 * critical points of F split [0, 1] into monotone pieces, searched from t = 1 down;
 * the first piece with a sign change is bisected (params.mode.z steps), then refined by
 * Newton (params.mode.w).
 * Compile-time variants (defines): SHADING (PHONG / NORMAL / FIELD / DEBUG),
 * EXACT_NORMAL (exact ∇C or the blended-quadric normal), NEAR_PASS, and the stage of
 * the early-depth scheme of shaders/draw.py: ROOT_PASS (root test only, writes the
 * tetrahedron id, over the projected triangles), RESOLVE_PASS, TO_TARGET (colour
 * target = (rgb, hit depth); the resolve writes depth 1 for "no hit"),
 * WRITE_DEPTH (gl_FragDepth = hit depth), WIDEN_CHORD (ROOT and RESOLVE: the root is
 * searched on t in [-T_EPS, 1 + T_EPS], so a root on a face shared by two tetrahedra
 * is found whichever way float32 rounds each one's chord).
 * Emits: frag_color (Phong with a headlight / normal / field heat map; through
 * srgb_to_framebuffer_space when compiled with TO_FRAMEBUFFER), gl_FragDepth of the hit
 * point (WRITE_DEPTH); discards where F has no root.
 */

#if WIDEN_CHORD
#  define T_EPS_A (-(T_EPS))
#  define T_EPS_B (1.0 + 2.0 * (T_EPS))
/* G(s) = F(T_EPS_A + T_EPS_B s): the cubic's coefficients on the widened interval. */
vec4 widen_chord(vec4 F)
{
  float a = T_EPS_A, b = T_EPS_B;
  return vec4(F.x + a * (F.y + a * (F.z + a * F.w)),
              b * (F.y + a * (2.0 * F.z + 3.0 * a * F.w)),
              b * b * (F.z + 3.0 * a * F.w),
              b * b * b * F.w);
}
#endif

/* The packed quadrics (tetra_common.glsl fetch_quadric) of vertices `vid`. */
void fetch_tet_quadrics(ivec4 vid, out vec4 K0[4], out vec4 K1[4], out vec2 K2[4])
{
  for (int i = 0; i < 4; i++) {
    fetch_quadric(vid[i], K0[i], K1[i], K2[i]);
  }
}

/* The quadric of barycentric weights w, blended in packed form (10 coefficients, not 16). */
mat4 blend_quadric(vec4 w, vec4 K0[4], vec4 K1[4], vec2 K2[4])
{
  return unpack_quadric(w[0] * K0[0] + w[1] * K0[1] + w[2] * K0[2] + w[3] * K0[3],
                        w[0] * K1[0] + w[1] * K1[1] + w[2] * K1[2] + w[3] * K1[3],
                        w[0] * K2[0] + w[1] * K2[1] + w[2] * K2[2] + w[3] * K2[3]);
}

/* p̂ Q p̂ᵀ from the packed coefficients: a x² + b y² + c z² + 2 (d xy + e xz + f yz)
 * + 2 (g x + h y + i z) + j. */
float packed_form(vec4 k0, vec4 k1, vec2 k2, vec3 p)
{
  return dot(k0.xyz, p * p) + 2.0 * (dot(vec3(k0.w, k1.x, k1.y), p.xxy * p.yzz) + dot(vec3(k1.zw, k2.x), p)) + k2.y;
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

/* Colour of the hit p with normal ∇C (or the blended-quadric normal), by the shading
 * mode, with a headlight. */
vec4 shade(vec3 p, vec3 grad)
{
  vec4 ph = vec4(p, 1.0);
  vec3 n = normalize(mat3(params.normal_matrix) * grad);
  vec3 eye_pos = (params.model_view * ph).xyz;
  vec3 to_eye = (params.flags.y != 0) ? normalize(-eye_pos) : vec3(0.0, 0.0, 1.0);
  if (dot(n, to_eye) < 0.0) {
    n = -n; /* seen from inside: light the side facing the viewer */
  }

#if SHADING == SHADING_NORMAL
  vec3 rgb = 0.5 * n + 0.5;
#else
#  if SHADING == SHADING_FIELD
  /* |∇C| - 1 (C as a signed distance): blue below, green at 1, red above */
  vec3 base = heat(0.5 + 0.5 * (length(grad) - 1.0));
#  else
  vec3 base = params.color.rgb;
#  endif
  /* Phong with a headlight: the light sits at the eye */
  float diffuse = max(dot(n, to_eye), 0.0);
  float d3 = diffuse * diffuse * diffuse, d6 = d3 * d3, d12 = d6 * d6, d24 = d12 * d12;
  float specular = d24 * d24; /* diffuse^48 */
  vec3 rgb = base * (0.18 + 0.82 * diffuse) + vec3(0.25 * specular);
#endif
  vec4 color = vec4(clamp(rgb, 0.0, 1.0), params.color.a);
#if TO_FRAMEBUFFER
  color = srgb_to_framebuffer_space(color);
#endif
  return color;
}

#if defined(NEAR_PASS) || RESOLVE_PASS
#  define CLIPPED_RAY 1
#else
#  define CLIPPED_RAY 0
#endif
/* No surface at this fragment.  The resolve writes "no hit" (a = window depth 1)
 * instead of discarding: the composite then needs no cleared target. */
#if RESOLVE_PASS
#  define NO_HIT \
    { \
      frag_color = vec4(0.0, 0.0, 0.0, 1.0); \
      return; \
    }
#else
#  define NO_HIT discard
#endif

void main()
{
#if SHADING == SHADING_DEBUG
  frag_color = vec4(float(v_case), float(v_tet), 0.0, 1.0);
  gl_FragDepth = gl_FragCoord.z;
#else

  vec3 p_in, p_out;
  vec4 F;
#if CLIPPED_RAY
  /* the pixel's ray from the near plane to the far plane, clipped by the tet (RESOLVE:
   * the tet the root pass kept for this pixel, clipped at λ >= -CLIP_EPS so rounding
   * cannot lose a pixel at the tet's rim); the chord's cubic from the tet's Bernstein
   * form (tetra_bernstein.glsl), as in the root pass */
#  if RESOLVE_PASS
  int m = int(texelFetch(ids, ivec2(gl_FragCoord.xy), 0).r + 0.5);
  if (m < 0) {
    discard;
  }
#  else
  int m = v_tet;
#  endif
  vec3 V0;
  mat3 Einv;
  /* the ray: from its near-plane point r0 (the unprojection of window depth 0 has no
   * cancellation, unlike that of the far plane) along its direction from
   * params.ray_dir (core/camera.ray_direction_matrix, exact in float64 on the CPU);
   * parametrised by s from o, the foot of the tet's v0 on it, so the barycentric coordinates
   * l(s) = l0 + s dl stay of the tet's size and carry no rounding from points far
   * along the ray */
  vec2 ndc = (gl_FragCoord.xy - params.viewport.xy) / params.viewport.zw * 2.0 - 1.0;
  vec4 h0 = params.inv_mvp * vec4(ndc, -1.0, 1.0);
  vec3 r0 = h0.xyz / h0.w;
  vec3 dir = normalize(mat3(params.ray_dir) * vec3(ndc, 1.0));
  fetch_lambda_map(m, V0, Einv);
  float s_near = dot(V0 - r0, dir);
  vec3 o = r0 + s_near * dir;
  vec4 l0 = barycentric(o, V0, Einv);
  vec3 dl3 = Einv * dir;
  vec4 dl = vec4(-dl3.x - dl3.y - dl3.z, dl3);
  /* the chord between the exact crossings of the faces (λ_i = 0), not before the near
   * plane (s = -s_near); the slack only decides whether the ray meets the tet at all (a
   * ray grazing the rim, outside by rounding, takes the slack chord); hits beyond the
   * far plane are dropped by their depth below */
  float s_enter = -s_near, s_exit = 1e30, e_enter = -s_near, e_exit = 1e30;
  vec4 s_face = -l0 / dl, e_face = s_face - CLIP_EPS / dl;
  /* a face the ray runs along (λ_i changes by under 1e-6 across the tet: rounding
   * decides the sign of dl_i, and -l0_i / dl_i would cut the chord anywhere) only
   * decides, by l0_i, whether the ray is in the tet */
  vec4 adl = abs(dl);
  float parallel = 1e-6 * max(max(adl.x, adl.y), max(adl.z, adl.w));
  for (int i = 0; i < 4; i++) {
    if (dl[i] > parallel) {
      s_enter = max(s_enter, s_face[i]);
      e_enter = max(e_enter, e_face[i]);
    }
    else if (dl[i] < -parallel) {
      s_exit = min(s_exit, s_face[i]);
      e_exit = min(e_exit, e_face[i]);
    }
    else if (l0[i] < -CLIP_EPS) {
      NO_HIT;
    }
  }
  if (!(e_enter < e_exit) || !(e_exit < 1e29)) {
    NO_HIT;
  }
  if (!(s_enter < s_exit)) {
    s_enter = e_enter;
    s_exit = e_exit;
  }
  vec4 w_in = clamp(l0 + s_enter * dl, 0.0, 1.0);
  vec4 w_out = clamp(l0 + s_exit * dl, 0.0, 1.0);
  w_in /= dot(w_in, vec4(1.0));
  w_out /= dot(w_out, vec4(1.0));
  p_in = o + s_enter * dir;
  p_out = o + s_exit * dir;
  vec4 S0, S1, S2, S3, S4;
  fetch_bernstein(m, S0, S1, S2, S3, S4);
  float ext = 0.0;
#  if WIDEN_CHORD
  /* more than the root pass, so every root it found is found again */
  ext = chord_widening(s_exit - s_enter, dl);
  w_in -= ext * dl;
  w_out += ext * dl;
#  endif
  F = bernstein_to_power(chord_bernstein(S0, S1, S2, S3, S4, w_in, w_out));
#else
  p_in = v_p_in;
  mat4 Q_in = unpack_quadric(v_q_in_0, v_q_in_1, v_q_in_2);
  float w_out = 1.0 / v_k_out;
  p_out = v_p_out_k * w_out;
  mat4 Q_out = unpack_quadric(v_q_out_0 * w_out, v_q_out_1 * w_out, v_q_out_2 * w_out);

  /* chord cubic (core/quadric.chord_cubic): a = p̂_in, b = p̂_out, d = a - b, D = A - B */
  vec4 a = vec4(p_in, 1.0), b = vec4(p_out, 1.0);
  vec4 d = a - b;
  mat4 D = Q_in - Q_out;
  vec4 Bb = Q_out * b, Db = D * b;
  F = vec4(dot(b, Bb),
           2.0 * dot(d, Bb) + dot(b, Db),
           dot(d, Q_out * d) + 2.0 * dot(d, Db),
           dot(d, D * d));
#  if WIDEN_CHORD
  /* the chord widened to t in [-T_EPS, 1 + T_EPS], t = T_EPS_A + T_EPS_B s, s in [0, 1]:
   * a root on (or by rounding just beyond) a face shared by two tetrahedra is found by
   * both, whatever each one's float32 chord says about the sign at the face */
  F = widen_chord(F);
#  endif
#endif
  /* Bernstein coefficients of F on [0, 1]: all of one sign -> no root (most fragments).
   * GPUs skip the rest for such pixels.  llvmpipe (Mesa 22.3, measured) runs the
   * straight-line code for every fragment, discards and ifs included (loops stop once
   * no pixel of a block is left in them), so on it the cost is the shader's length
   * times the fragments: keep the shader short. */
  vec4 Bz = vec4(F.x, F.x + F.y / 3.0, F.x + (2.0 * F.y + F.z) / 3.0, F.x + F.y + F.z + F.w);
  bool live = !(all(greaterThan(Bz, vec4(0.0))) || all(lessThan(Bz, vec4(0.0))));
  float lo = 0.0, hi = 1.0;
  bool s_hi = false;
  if (live) {
    live = bracket_first_root(F, lo, hi, s_hi);
  }
  if (!live) {
    NO_HIT;
  }
#if ROOT_PASS
  /* the root test only: the depth test keeps the rasterised entry depth, and the colour
   * target the id, of the nearest tetrahedron whose chord has a root (tets are disjoint
   * along the ray, so that one holds the first hit); no gl_FragDepth, so the depth test
   * runs before the shader */
  frag_color = vec4(float(v_tet), 0.0, 0.0, 1.0);
#else
  if (live) {
    float t = refine_root(F, lo, hi, s_hi, params.mode.z, params.mode.w, live);
#if WIDEN_CHORD && !CLIPPED_RAY
    t = T_EPS_A + T_EPS_B * t; /* back to the chord parameter */
#endif
#  if CLIPPED_RAY
    /* the hit on the ray, at the parameter of the root on the widened chord, and its
     * barycentric coordinates (for the gradient) from the chord's ends */
    vec4 l_hit = mix(w_out, w_in, t);
    vec3 p = o + mix(s_exit + ext, s_enter - ext, t) * dir;
#  else
    vec3 p = mix(p_out, p_in, t);
#  endif
    vec4 clip = mvp * vec4(p, 1.0);
    float depth = 0.5 * clip.z / clip.w + 0.5;
    if (depth > 1.0) {
      NO_HIT;
    }
#  if !RESOLVE_PASS
    depth = max(depth, gl_FragCoord.z); /* not in front of the rasterised entry */
#  endif
#  if WRITE_DEPTH
    gl_FragDepth = depth;
#  endif
    vec4 ph = vec4(p, 1.0);
#  if CLIPPED_RAY
    /* exact: ∇C = Σ_i (∂C/∂λ_i) ∇λ_i, ∇λ_1..3 = the rows of Einv, ∇λ_0 = -their sum;
     * blended: the seed's 2 Q(p)[0:3,:] p̂ with Q(p) = Σ_i λ_i Q_i */
#    if EXACT_NORMAL
    vec4 dC = bernstein_dlambda(S0, S1, S2, S3, S4, l_hit);
    vec3 grad = (dC.yzw - dC.x) * Einv;
#    else
    vec4 K0[4], K1[4];
    vec2 K2[4];
    fetch_tet_quadrics(fetch_tet(m), K0, K1, K2);
    vec3 grad = 2.0 * (blend_quadric(l_hit, K0, K1, K2) * ph).xyz;
#    endif
#  else
    /* normal: the blended quadric's 2 Q(p)[0:3,:] p̂; the exact gradient of C adds
     * Σ_i (p̂ Q_i p̂ᵀ) ∇λ_i = (p̂ R_x p̂ᵀ, p̂ R_y p̂ᵀ, p̂ R_z p̂ᵀ) */
    vec3 grad = 2.0 * ((t * Q_in + (1.0 - t) * Q_out) * ph).xyz;
#    if EXACT_NORMAL
    mat4 Rx = unpack_quadric(v_rx_0, v_rx_1, v_rx_2);
    mat4 Ry = unpack_quadric(v_ry_0, v_ry_1, v_ry_2);
    mat4 Rz = unpack_quadric(v_rz_0, v_rz_1, v_rz_2);
    grad += vec3(dot(ph, Rx * ph), dot(ph, Ry * ph), dot(ph, Rz * ph));
#    endif
#  endif
    frag_color = shade(p, grad);
#  if TO_TARGET
    frag_color.a = depth; /* hit colour and window depth, composited by tetra_composite */
#  endif
  }
#endif
#endif /* SHADING != SHADING_DEBUG */
}
