/* The cubic C of one tetrahedron in Bernstein–Bézier form (CPU twin:
 * core/bernstein.packed_bernstein): C(λ) = Σ_ijk S_ijk λ_i λ_j λ_k over the
 * tetrahedron's barycentric coordinates λ, S symmetric, stored as its 20 distinct
 * entries S_ijk (i <= j <= k, lexicographic) in five texels of the `bernstein` texture.
 *
 * Receives (declared in shaders/program.py): sampler `bernstein` (RGBA32F, five texels
 * per uploaded tetrahedron, in upload order).
 * Emits nothing: helpers only.  The chord's cubic comes from blossoms,
 * F(t) = C(t λ_in + (1 - t) λ_out) has Bernstein coefficients on [0, 1]
 * (C(λ_out), B(λ_in, λ_out, λ_out), B(λ_in, λ_in, λ_out), C(λ_in)) with the blossom
 * B(x, y, z) = Σ_ijk S_ijk x_i y_j z_k = xᵀ L(z) y, L(z)_ij = Σ_k S_ijk z_k; and
 * ∂C/∂λ_i = 3 (L(λ) λ)_i gives the exact gradient.  No quadric is blended per pixel and
 * everything is local to the tetrahedron (values of the size of C there).
 */

void fetch_bernstein(int id, out vec4 S0, out vec4 S1, out vec4 S2, out vec4 S3, out vec4 S4)
{
  S0 = texelFetch(bernstein, texel_of(5 * id), 0);
  S1 = texelFetch(bernstein, texel_of(5 * id + 1), 0);
  S2 = texelFetch(bernstein, texel_of(5 * id + 2), 0);
  S3 = texelFetch(bernstein, texel_of(5 * id + 3), 0);
  S4 = texelFetch(bernstein, texel_of(5 * id + 4), 0);
}

/* L(z)_ij = Σ_k S_ijk z_k, the 20 entries numbered 0 (000) 1 (001) 2 (002) 3 (003)
 * 4 (011) 5 (012) 6 (013) 7 (022) 8 (023) 9 (033) 10 (111) 11 (112) 12 (113) 13 (122)
 * 14 (123) 15 (133) 16 (222) 17 (223) 18 (233) 19 (333). */
mat4 contract_bernstein(vec4 S0, vec4 S1, vec4 S2, vec4 S3, vec4 S4, vec4 z)
{
  float l00 = dot(S0, z);
  float l01 = dot(vec4(S0.y, S1.x, S1.y, S1.z), z);
  float l02 = dot(vec4(S0.z, S1.y, S1.w, S2.x), z);
  float l03 = dot(vec4(S0.w, S1.z, S2.x, S2.y), z);
  float l11 = dot(vec4(S1.x, S2.z, S2.w, S3.x), z);
  float l12 = dot(vec4(S1.y, S2.w, S3.y, S3.z), z);
  float l13 = dot(vec4(S1.z, S3.x, S3.z, S3.w), z);
  float l22 = dot(vec4(S1.w, S3.y, S4.x, S4.y), z);
  float l23 = dot(vec4(S2.x, S3.z, S4.y, S4.z), z);
  float l33 = dot(vec4(S2.y, S3.w, S4.z, S4.w), z);
  return mat4(vec4(l00, l01, l02, l03), vec4(l01, l11, l12, l13), vec4(l02, l12, l22, l23),
              vec4(l03, l13, l23, l33));
}

/* Bernstein coefficients on [0, 1] of F(t) = C(t l_in + (1 - t) l_out). */
vec4 chord_bernstein(vec4 S0, vec4 S1, vec4 S2, vec4 S3, vec4 S4, vec4 l_in, vec4 l_out)
{
  vec4 Lo = contract_bernstein(S0, S1, S2, S3, S4, l_out) * l_out;
  vec4 Li = contract_bernstein(S0, S1, S2, S3, S4, l_in) * l_in;
  return vec4(dot(l_out, Lo), dot(l_in, Lo), dot(l_out, Li), dot(l_in, Li));
}

/* Power-basis coefficients (F0 + F1 t + F2 t² + F3 t³) of Bernstein coefficients b. */
vec4 bernstein_to_power(vec4 b)
{
  return vec4(b.x, 3.0 * (b.y - b.x), 3.0 * (b.z - 2.0 * b.y + b.x), b.w - 3.0 * b.z + 3.0 * b.y - b.x);
}

/* (∂C/∂λ_i) at λ, i = 0..3, for ∇C = Σ_i (∂C/∂λ_i) ∇λ_i. */
vec4 bernstein_dlambda(vec4 S0, vec4 S1, vec4 S2, vec4 S3, vec4 S4, vec4 l)
{
  return 3.0 * (contract_bernstein(S0, S1, S2, S3, S4, l) * l);
}

#ifdef T_ABS
/* How far to widen, at both ends, a chord of `len` units of its parameter along `dir`
 * (the ray's direction of travel in λ per unit of the parameter): by
 * max(T_EPS |chord|, T_ABS) in λ, returned in units of the parameter.  A root on (or, by
 * rounding, just beyond) a face shared by two tetrahedra is then found by both, however
 * short either chord is; the extension evaluates the tet's cubic a hair outside it,
 * where C continues its neighbour's to first order. */
float chord_widening(float len, vec4 dir)
{
  return max(T_EPS * len, T_ABS * inversesqrt(dot(dir, dir)));
}
#endif
