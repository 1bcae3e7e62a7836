/* Root finding on a chord's cubic F(t) = F0 + F1 t + F2 t² + F3 t³, t in [0, 1]
 * (t = 1 is the entry, nearest the viewer).  Shared by the ray-casting stages.
 * Receives / emits nothing: functions only.
 */

float cubic(vec4 F, float t)
{
  return F.x + t * (F.y + t * (F.z + t * F.w));
}

float cubic_slope(vec4 F, float t)
{
  return F.y + t * (2.0 * F.z + t * 3.0 * F.w);
}

/* The root of F nearest the viewer: the largest t in [0, 1] where F changes sign ("> 0"
 * against "<= 0", as the CPU reference).  Returns false when there is none. */
bool bracket_first_root(vec4 F, out float lo, out float hi, out bool s_hi)
{
  /* critical points r_lo <= r_hi of F'(t) = F1 + 2 F2 t + 3 F3 t^2, clamped to [0, 1]:
   * the knots 1 >= b >= c >= 0 split [0, 1] into monotone pieces, searched from t = 1 */
  float qa = 3.0 * F.w, qb = 2.0 * F.z, qc = F.y;
  float r_hi = 0.0, r_lo = 0.0;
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
  else if (qb != 0.0) {
    r_hi = -qc / qb;
  }
  float b = clamp(r_hi, 0.0, 1.0);
  float c = clamp(r_lo, 0.0, b);
  bool s1 = cubic(F, 1.0) > 0.0, sb = cubic(F, b) > 0.0, sc = cubic(F, c) > 0.0,
       s0 = F.x > 0.0;
  lo = (s1 != sb) ? b : (sb != sc) ? c : 0.0;
  hi = (s1 != sb) ? 1.0 : (sb != sc) ? b : c;
  s_hi = (s1 != sb) ? s1 : (sb != sc) ? sb : sc;
  return (s1 != sb) || (sb != sc) || (sc != s0);
}

/* Bisection of the bracket, then Newton from its secant point, kept in the bracket,
 * until a step moves t by at most 1e-7 (trip counts 0 for dead pixels, so GPUs with
 * real branching skip the loops). */
float refine_root(vec4 F, float lo, float hi, bool s_hi, int bisections, int newtons, bool live)
{
  int n_bisect = live ? bisections : 0;
  for (int i = 0; i < n_bisect; i++) {
    float mid = 0.5 * (lo + hi);
    bool upper = (cubic(F, mid) > 0.0) == s_hi;
    hi = upper ? mid : hi;
    lo = upper ? lo : mid;
  }
  float f_lo = cubic(F, lo), f_hi = cubic(F, hi);
  float t = (f_lo != f_hi) ? clamp(lo + (hi - lo) * f_lo / (f_lo - f_hi), lo, hi) : 0.5 * (lo + hi);
  int n_newton = live ? newtons : 0;
  for (int i = 0; i < n_newton; i++) {
    float slope = cubic_slope(F, t);
    float t_next = (slope != 0.0) ? clamp(t - cubic(F, t) / slope, lo, hi) : t;
    bool done = abs(t_next - t) <= 1e-7;
    t = t_next;
    if (done) {
      break; /* converged in float32 (t is in [0, 1]); a block of pixels leaves the
              * loop once all of them have */
    }
  }
  return t;
}
