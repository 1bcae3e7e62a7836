/* Fragment stage of the resolve pass (shaders/draw.py), drawn over the object's cover:
 * the surface at this pixel, in the tetrahedron the root pass kept for it.
 *
 * Receives: sampler `ids` (the root pass's upload id per pixel, -1 for none), samplers
 * `gradient_nodes` (RGBA32F: x, y, z, 0 per edge node of the smooth gradient; the
 * vertices' nodes are in `positions` and `quadrics`, tetra_common.glsl) and
 * `tet_edges` (RGBA32F, three texels per two tets: the indices of each tet's six edge
 * nodes as floats; shaders/prepare.py), the data textures of tetra_common.glsl
 * and tetra_bernstein.glsl, `params` and `mvp`.
 * The chord is the pixel's ray from the near plane (params.inv_mvp, params.ray_dir)
 * clipped against the tetrahedron's barycentric coordinates (at λ >= -CLIP_EPS, so
 * rounding cannot lose a pixel at the tet's rim) and widened at both ends by more than
 * the root pass widens its chords (chord_widening), so every root the root pass found
 * is found again; its cubic F(t) = C(t λ_in + (1 - t) λ_out) comes from the tet's
 * Bernstein form (tetra_bernstein.glsl).  The root nearest the viewer (the largest t in
 * [0, 1]; t = 1 is the entry) is bracketed on the monotone pieces of F, bisected
 * (params.mode.z steps) and refined by Newton (params.mode.w), tetra_roots.glsl.
 * Compile-time variants (defines): SHADING (PHONG / NORMAL / FIELD), NORMAL_MODE (the
 * normal, core/normals.py: NORMAL_SMOOTH the smooth gradient, continuous across tet
 * faces, from `gradient_nodes` and `tet_edges`; NORMAL_GRADIENT the exact
 * ∇C = Σ_i (∂C/∂λ_i) ∇λ_i; NORMAL_BLENDED the blended-quadric normal 2 Q(p)[0:3,:] p̂
 * of the TetraQuads thesis).
 * Emits: frag_color = (shaded rgb, window depth of the hit) for the composite; (0, 0, 0,
 * 1) where the chord has no root ("no hit": the composite then needs no cleared target).
 */

#define NORMAL_GRADIENT 0
#define NORMAL_BLENDED 1
#define NORMAL_SMOOTH 2

/* The smooth gradient's node at vertex v: the slots its position and packed quadric
 * leave free (shaders/prepare.py). */
vec3 vertex_node(int v)
{
  return vec3(texelFetch(positions, texel_of(v), 0).w, texelFetch(quadrics, texel_of(3 * v + 2), 0).zw);
}

vec3 edge_node(int i)
{
  return texelFetch(gradient_nodes, texel_of(i), 0).xyz;
}

/* The smooth gradient (CPU twin: core/normals.SmoothGradient.at) at barycentric
 * coordinates l of tet `id`: the quadratic Lagrange interpolation of its ten nodes,
 * Σ_k l_k (2 l_k - 1) G_k over the corners (node = vertex index) plus
 * Σ_{a<b} 4 l_a l_b G_ab over the edges 01 02 03 12 13 23 (nodes from `tet_edges`). */
vec3 smooth_gradient(int id, vec4 l)
{
  ivec4 vid = fetch_tet(id);
  /* tet 2j: texel 3j and the xy of 3j + 1; tet 2j + 1: the zw of 3j + 1 and 3j + 2 */
  int odd = id & 1;
  vec4 t0 = texelFetch(tet_edges, texel_of(3 * (id >> 1) + odd), 0);
  vec4 t1 = texelFetch(tet_edges, texel_of(3 * (id >> 1) + odd + 1), 0);
  ivec4 e0 = ivec4((odd != 0 ? vec4(t0.zw, t1.xy) : t0) + 0.5);
  ivec2 e1 = ivec2((odd != 0 ? t1.zw : t1.xy) + 0.5);
  vec4 c = l * (2.0 * l - 1.0);
  vec3 g = c.x * vertex_node(vid.x) + c.y * vertex_node(vid.y) + c.z * vertex_node(vid.z) + c.w * vertex_node(vid.w);
  vec3 e = l.x * l.y * edge_node(e0.x) + l.x * l.z * edge_node(e0.y) + l.x * l.w * edge_node(e0.z) +
           l.y * l.z * edge_node(e0.w) + l.y * l.w * edge_node(e1.x) + l.z * l.w * edge_node(e1.y);
  return g + 4.0 * e;
}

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

/* Colour of the hit p with normal `grad` (of NORMAL_MODE), by the shading mode, with a
 * headlight. */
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
  return vec4(clamp(rgb, 0.0, 1.0), params.color.a);
}

/* No surface at this fragment. */
#define NO_HIT \
  { \
    frag_color = vec4(0.0, 0.0, 0.0, 1.0); \
    return; \
  }

void main()
{
  int m = int(texelFetch(ids, ivec2(gl_FragCoord.xy), 0).r + 0.5);
  if (m < 0) {
    discard;
  }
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
  vec4 S0, S1, S2, S3, S4;
  fetch_bernstein(m, S0, S1, S2, S3, S4);
  /* more than the root pass, so every root it found is found again */
  float ext = chord_widening(s_exit - s_enter, dl);
  w_in -= ext * dl;
  w_out += ext * dl;
  vec4 F = bernstein_to_power(chord_bernstein(S0, S1, S2, S3, S4, w_in, w_out));
  /* Bernstein coefficients of F on [0, 1]: all of one sign -> no root (most fragments).
   * GPUs skip the rest for such pixels; a software rasteriser runs the straight-line
   * code for every fragment, discards and ifs included (loops stop once no pixel of a
   * block is left in them), so the shader is kept short. */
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
  float t = refine_root(F, lo, hi, s_hi, params.mode.z, params.mode.w, live);
  /* the hit on the ray, at the parameter of the root on the widened chord, and its
   * barycentric coordinates (for the gradient) from the chord's ends */
  vec4 l_hit = mix(w_out, w_in, t);
  vec3 p = o + mix(s_exit + ext, s_enter - ext, t) * dir;
  vec4 clip = mvp * vec4(p, 1.0);
  float depth = 0.5 * clip.z / clip.w + 0.5;
  if (depth > 1.0) {
    NO_HIT;
  }
  /* exact: ∇C = Σ_i (∂C/∂λ_i) ∇λ_i, ∇λ_1..3 = the rows of Einv, ∇λ_0 = -their sum;
   * smooth: smooth_gradient; blended: 2 Q(p)[0:3,:] p̂ with Q(p) = Σ_i λ_i Q_i */
#if NORMAL_MODE == NORMAL_GRADIENT
  vec4 dC = bernstein_dlambda(S0, S1, S2, S3, S4, l_hit);
  vec3 grad = (dC.yzw - dC.x) * Einv;
#elif NORMAL_MODE == NORMAL_SMOOTH
  vec3 grad = smooth_gradient(m, l_hit);
#else
  vec4 K0[4], K1[4];
  vec2 K2[4];
  fetch_tet_quadrics(fetch_tet(m), K0, K1, K2);
  vec3 grad = 2.0 * (blend_quadric(l_hit, K0, K1, K2) * vec4(p, 1.0)).xyz;
#endif
  frag_color = shade(p, grad);
  frag_color.a = depth; /* hit colour and window depth, composited by tetra_composite */
}
