/* Shared by the root and resolve stages (prepended to each): data pulling and quadric
 * algebra.
 *
 * Receives (declared in shaders/program.py, laid out as shaders/layout.py says):
 * samplers `positions` (one RGBA32F texel per vertex: x, y, z, then G_x), `quadrics`
 * (three texels per vertex: the packed coefficients a..j of core/quadric.py, then G_y,
 * G_z; G is the vertex's node of the smooth gradient, tetra_frag.glsl),
 * `tets` (one texel per tetrahedron: its four vertex indices stored as floats, in upload
 * order), `order` (R32F: the upload id of the m-th tetrahedron of the view's draw
 * order), `bernstein` (tetra_bernstein.glsl), `lambda_map` (three texels per
 * tetrahedron: its barycentric map, fetch_lambda_map); push constant `mvp` (object ->
 * clip); uniform buffer `params` (struct TetraParams).
 * Emits nothing: helper functions only.
 */

#define SHADING_PHONG 0
#define SHADING_NORMAL 1
#define SHADING_FIELD 2

/* Element i of a data texture: texel (i mod W, i div W), W = 2^TEXTURE_WIDTH_LOG2 (a
 * power of two: no integer division, which is slow on llvmpipe). */
ivec2 texel_of(int i)
{
  return ivec2(i & ((1 << TEXTURE_WIDTH_LOG2) - 1), i >> TEXTURE_WIDTH_LOG2);
}

vec3 fetch_position(int v)
{
  return texelFetch(positions, texel_of(v), 0).xyz;
}

/* The four vertex indices of tetrahedron `id` (upload order). */
ivec4 fetch_tet(int id)
{
  return ivec4(texelFetch(tets, texel_of(id), 0) + 0.5);
}

/* The upload id of the m-th tetrahedron of the current draw order. */
int fetch_draw_id(int m)
{
  return int(texelFetch(order, texel_of(m), 0).r + 0.5);
}

/* The m-th tetrahedron of the draw order: its upload id, vertices and clip positions;
 * returns whether it crosses the near plane (a vertex in front of it or behind the eye),
 * where projecting it breaks down. */
bool project_tet(int m, out int id, out vec3 V[4], out vec4 c[4])
{
  id = fetch_draw_id(m);
  ivec4 vid = fetch_tet(id);
  bool near = false;
  for (int i = 0; i < 4; i++) {
    V[i] = fetch_position(vid[i]);
    c[i] = mvp * vec4(V[i], 1.0);
    near = near || (c[i].z < -c[i].w) || (c[i].w <= 0.0);
  }
  return near;
}

/* Tetrahedron `id`'s barycentric map (shaders/prepare.lambda_map): its first vertex
 * v0 and the inverse edge matrix Einv (rows ∇λ_1..3), so λ_1..3 = Einv (p - v0). */
void fetch_lambda_map(int id, out vec3 v0, out mat3 Einv)
{
  vec4 r1 = texelFetch(lambda_map, texel_of(3 * id), 0);
  vec4 r2 = texelFetch(lambda_map, texel_of(3 * id + 1), 0);
  vec4 r3 = texelFetch(lambda_map, texel_of(3 * id + 2), 0);
  Einv = transpose(mat3(r1.xyz, r2.xyz, r3.xyz));
  v0 = vec3(r1.w, r2.w, r3.w);
}

/* The 10 packed coefficients of vertex v's quadric as (a b c d), (e f g h), (i j). */
void fetch_quadric(int v, out vec4 k0, out vec4 k1, out vec2 k2)
{
  k0 = texelFetch(quadrics, texel_of(3 * v), 0);
  k1 = texelFetch(quadrics, texel_of(3 * v + 1), 0);
  k2 = texelFetch(quadrics, texel_of(3 * v + 2), 0).xy;
}

/* Q = [[a,d,e,g],[d,b,f,h],[e,f,c,i],[g,h,i,j]] (symmetric, so rows = columns). */
mat4 unpack_quadric(vec4 k0, vec4 k1, vec2 k2)
{
  return mat4(vec4(k0.x, k0.w, k1.x, k1.z),
              vec4(k0.w, k0.y, k1.y, k1.w),
              vec4(k1.x, k1.y, k0.z, k2.x),
              vec4(k1.z, k1.w, k2.x, k2.y));
}
