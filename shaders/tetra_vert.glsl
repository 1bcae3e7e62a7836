/* Vertex stage = the seed's geometry stage (brief §2.2; CPU twin: core/projection.py).
 *
 * Receives: the vertex attribute `corner_id` = 8 m + slot (m = the tetrahedron's
 * position in the draw order, texture `order`; slot 0 = the centre corner, 1..4 = the
 * silhouette ring; an index buffer makes the four triangles (0 1 2) (0 2 3) (0 3 4) (0 4 1), so
 * the vertex stage runs 5 times per tetrahedron, not 12, in one draw without
 * instancing); the textures and `mvp` of tetra_common.glsl.
 * Every invocation projects its tetrahedron's four vertices, classifies the projection
 * by the signs of the points' affine dependence λ (four triangles when the diagonals
 * v1v3 and v2v4 cross, else three around the inner vertex v3; only a zero hull area is
 * dropped) and emits its own corner.
 * Emits: gl_Position = clip position of p_in; p_in, Q_in (perspective-correct: linear
 * over the front triangle); k p_out, k Q_out and k with k = w_in / w_out (p_out, Q_out
 * are linear over the back triangle, whose corners have other clip w: the fragment
 * stage divides by k, see below); flat tetrahedron id and case.  Degenerate triangles
 * collapse to a point.
 *
 * Exact chords (brief §3): p_out / w_out and 1 / w_out are affine in screen space, i.e.
 * no_perspective-interpolated.  A screen-affine f equals smooth(w_in f) / smooth(w_in)
 * (screen barycentrics = 3D barycentrics × w_in / w_in(pixel)), so
 * p_out = smooth(w_in p_out / w_out) / smooth(w_in / w_out) — the same quotient with
 * perspective-correct attributes only.  That form survives the rasteriser's clipping
 * at the screen edges, where llvmpipe's clipper interpolated the no_perspective form
 * wrongly (measured: a missed strip of roots along the image border).
 * Also emits the flat R_x, R_y, R_z = Σ_i (∂λ_i/∂x_d) Q_i (constant per tet) of the
 * exact gradient.  Tetrahedra crossing the near plane (CASE_NEAR) are skipped here and
 * drawn by the NEAR_PASS variant, which emits a screen rectangle bounding their part
 * beyond the near plane, ray cast with ray/tet clipping in the fragment stage.
 */

float cross2(vec2 a, vec2 b)
{
  return a.x * b.y - a.y * b.x;
}

void emit_nothing()
{
  gl_Position = vec4(2.0, 2.0, 2.0, 1.0); /* the same point for all corners: no area */
  v_p_in = vec3(0.0);
  v_q_in_0 = vec4(0.0);
  v_q_in_1 = vec4(0.0);
  v_q_in_2 = vec2(0.0);
  v_p_out_k = vec3(0.0);
  v_q_out_0 = vec4(0.0);
  v_q_out_1 = vec4(0.0);
  v_q_out_2 = vec2(0.0);
  v_k_out = 1.0;
#if EXACT_NORMAL && !defined(NEAR_PASS)
  v_rx_0 = v_ry_0 = v_rz_0 = vec4(0.0);
  v_rx_1 = v_ry_1 = v_rz_1 = vec4(0.0);
  v_rx_2 = v_ry_2 = v_rz_2 = vec2(0.0);
#endif
}

void main()
{
  int m = corner_id >> SLOTS_LOG2;
  int slot = corner_id & ((1 << SLOTS_LOG2) - 1);

  int id;
  vec3 V[4];
  vec4 c[4];
  bool near = project_tet(m, id, V, c);
  v_tet = id;

#ifdef NEAR_PASS
  if (!near) {
    emit_nothing();
    v_case = CASE_DEGENERATE;
    return;
  }
  {
    /* Screen rectangle of the tetrahedron clipped to the far side of the near plane:
     * its vertices beyond the plane plus the edges' crossings (z + w = 0). */
    vec2 lo = vec2(1e30), hi = vec2(-1e30);
    for (int i = 0; i < 4; i++) {
      float di = c[i].z + c[i].w;
      if (di >= 0.0 && c[i].w > 0.0) {
        vec2 s = c[i].xy / c[i].w;
        lo = min(lo, s);
        hi = max(hi, s);
      }
      for (int j = i + 1; j < 4; j++) {
        float dj = c[j].z + c[j].w;
        if ((di < 0.0) != (dj < 0.0)) {
          vec4 x = mix(c[i], c[j], di / (di - dj));
          if (x.w > 0.0) {
            vec2 s = x.xy / x.w;
            lo = min(lo, s);
            hi = max(hi, s);
          }
        }
      }
    }
    lo = max(lo, vec2(-1.0));
    hi = min(hi, vec2(1.0));
    emit_nothing();
    v_case = CASE_NEAR;
    if (lo.x < hi.x && lo.y < hi.y) {
      /* rect corners: slots 0..3 = (lo,lo) (hi,lo) (hi,hi) (lo,hi), slot 4 = slot 0 */
      int q = slot & 3;
      vec2 s = vec2((q == 1 || q == 2) ? hi.x : lo.x, (q >= 2) ? hi.y : lo.y);
      gl_Position = vec4(s, -1.0 + 1e-6, 1.0);
    }
    return;
  }
#else
  if (near) {
    emit_nothing();
    v_case = CASE_NEAR;
    return;
  }

  /* --- combinatorics from the affine dependence λ of the four screen points
   * (core/projection.affine_dependence): Σ λ_i ŝ_i = 0, Σ λ_i = 0, |λ_i| / 2 = area of
   * the other three.  Two positive and two negative: the diagonals (equal signs) cross,
   * four triangles; otherwise the vertex of the lone sign lies in (or on) the triangle
   * of the others, three triangles.  Either way the centre corner is the screen point
   * Σ_{λ>0} λ_i ŝ_i / Σ_{λ>0} λ_i = Σ_{λ<0} λ_i ŝ_i / Σ_{λ<0} λ_i, seen on the positive
   * and on the negative vertices (the crossing of the diagonals; the inner vertex and
   * its partner on the opposite face), lifted perspective-correctly (3D weights ∝
   * screen weights / w).  All in vector arithmetic, without dynamic indexing (slow on
   * llvmpipe).  Boundary cases (a vertex on an edge, coincident projections) need no
   * special case; only a zero hull area is dropped. */
  vec2 s[4];
  for (int i = 0; i < 4; i++) {
    s[i] = c[i].xy / c[i].w;
  }
  vec4 lam = vec4(cross2(s[2] - s[1], s[3] - s[1]),
                  -cross2(s[2] - s[0], s[3] - s[0]),
                  cross2(s[1] - s[0], s[3] - s[0]),
                  -cross2(s[1] - s[0], s[2] - s[0]));
  float area = 0.25 * dot(abs(lam), vec4(1.0));
  vec4 pos = vec4(greaterThan(lam, vec4(0.0)));
  vec4 neg = vec4(lessThan(lam, vec4(0.0)));
  float n_pos = dot(pos, vec4(1.0)), n_neg = dot(neg, vec4(1.0));
  bool four = n_pos == 2.0 && n_neg == 2.0;
  mat4 C = mat4(c[0], c[1], c[2], c[3]);
  vec4 inv_w = 1.0 / vec4(c[0].w, c[1].w, c[2].w, c[3].w);
  vec4 W_pos = max(lam, 0.0) * inv_w;
  vec4 W_neg = max(-lam, 0.0) * inv_w;
  W_pos /= max(dot(W_pos, vec4(1.0)), 1e-30);
  W_neg /= max(dot(W_neg, vec4(1.0)), 1e-30);
  vec4 x_pos = C * W_pos, x_neg = C * W_neg;
  bool front_pos = x_pos.z / x_pos.w <= x_neg.z / x_neg.w;
  vec4 c_in = front_pos ? W_pos : W_neg; /* weights over the tet's vertices of the centre corner */
  vec4 c_out = front_pos ? W_neg : W_pos;
  /* three triangles: the inner vertex is the lone sign */
  bool inner_pos = n_pos <= n_neg;
  int tcase = four ? CASE_FOUR : (inner_pos == front_pos) ? CASE_THREE_FRONT : CASE_THREE_BACK;
  v_case = tcase;
  if (!(area > AREA_EPSILON)) {
    emit_nothing();
    v_case = CASE_DEGENERATE;
    return;
  }

  /* --- this invocation's corner: the centre (slot 0, in/out) or a silhouette vertex
   * (slots 1..4 = the ring's positions 0..3: four triangles, the signs alternate
   * (+ - + -), in index order within a sign; three triangles, the three outer vertices
   * in index order, then the first again, so the fourth triangle has no area) */
  vec4 w_in, w_out;
  if (slot == 0) {
    w_in = c_in;
    w_out = c_out;
  }
  else {
    vec4 before_pos = vec4(0.0, pos.x, pos.x + pos.y, pos.x + pos.y + pos.z);
    vec4 before_neg = vec4(0.0, neg.x, neg.x + neg.y, neg.x + neg.y + neg.z);
    vec4 outer = vec4(1.0) - (inner_pos ? pos : neg);
    vec4 before_outer = vec4(0.0, outer.x, outer.x + outer.y, outer.x + outer.y + outer.z);
    vec4 rank = four ? pos * 2.0 * before_pos + neg * (2.0 * before_neg + 1.0) :
                       outer * before_outer + (vec4(1.0) - outer) * 9.0;
    float q = (!four && slot == 4) ? 0.0 : float(slot - 1);
    w_in = vec4(equal(rank, vec4(q)));
    w_out = w_in;
  }
  mat4x3 P = mat4x3(V[0], V[1], V[2], V[3]);
#if EXACT_NORMAL
  /* ∇λ_i: rows of the inverse edge matrix (∇λ_0 = -Σ), for R_d = Σ_i (∂λ_i/∂x_d) Q_i */
  mat3 G = transpose(inverse(mat3(V[1] - V[0], V[2] - V[0], V[3] - V[0])));
  mat4x3 grad_l = mat4x3(-(G[0] + G[1] + G[2]), G[0], G[1], G[2]);
  vec4 rx0 = vec4(0.0), rx1 = vec4(0.0), ry0 = vec4(0.0), ry1 = vec4(0.0), rz0 = vec4(0.0),
       rz1 = vec4(0.0);
  vec2 rx2 = vec2(0.0), ry2 = vec2(0.0), rz2 = vec2(0.0);
#endif
  vec4 qi0 = vec4(0.0), qi1 = vec4(0.0), qo0 = vec4(0.0), qo1 = vec4(0.0);
  vec2 qi2 = vec2(0.0), qo2 = vec2(0.0);
  ivec4 vid = fetch_tet(id);
  for (int i = 0; i < 4; i++) {
    vec4 k0, k1;
    vec2 k2;
    fetch_quadric(vid[i], k0, k1, k2);
    qi0 += w_in[i] * k0;
    qi1 += w_in[i] * k1;
    qi2 += w_in[i] * k2;
    qo0 += w_out[i] * k0;
    qo1 += w_out[i] * k1;
    qo2 += w_out[i] * k2;
#if EXACT_NORMAL
    vec3 g = grad_l[i];
    rx0 += g.x * k0;
    rx1 += g.x * k1;
    rx2 += g.x * k2;
    ry0 += g.y * k0;
    ry1 += g.y * k1;
    ry2 += g.y * k2;
    rz0 += g.z * k0;
    rz1 += g.z * k1;
    rz2 += g.z * k2;
#endif
  }
#if EXACT_NORMAL
  v_rx_0 = rx0;
  v_rx_1 = rx1;
  v_rx_2 = rx2;
  v_ry_0 = ry0;
  v_ry_1 = ry1;
  v_ry_2 = ry2;
  v_rz_0 = rz0;
  v_rz_1 = rz1;
  v_rz_2 = rz2;
#endif
  gl_Position = C * w_in;
  float w_o = dot(vec4(c[0].w, c[1].w, c[2].w, c[3].w), w_out);
  float iw = gl_Position.w / w_o; /* k = w_in / w_out */

  v_p_in = P * w_in;
  v_q_in_0 = qi0;
  v_q_in_1 = qi1;
  v_q_in_2 = qi2;
  v_p_out_k = (P * w_out) * iw;
  v_q_out_0 = qo0 * iw;
  v_q_out_1 = qo1 * iw;
  v_q_out_2 = qo2 * iw;
  v_k_out = iw;
#endif
}
