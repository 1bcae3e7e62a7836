/* Vertex stage of the root pass (shaders/draw.py): the tetrahedra's own faces.
 *
 * Receives: the vertex attribute `corner_id` = 4 m + c (m = position in the draw order,
 * texture `order`; c = the corner, 0..3); an index buffer makes the four faces of each
 * tetrahedron, wound outward, so the rasteriser's back-face culling keeps exactly the
 * faces where the view rays enter (for a convex cell they tile its projection once,
 * as the projected tetrahedra of Shirley–Tuchman do); `eye` of the uniform buffer (object space: the eye
 * (x, y, z, 1), or (-d, 0) for an orthographic view along d); textures of
 * tetra_common.glsl and tetra_bernstein.glsl; `mvp`.
 * Emits: gl_Position = the corner's clip position (the rasteriser clips faces at the
 * near plane, so a front face of a tet crossing it still marks where the rays that
 * reach it enter the tet; the NEAR_FACES variant draws only the tets crossing the
 * near plane, the others' corners at one point, no area, and emits flat the clip
 * z + w of the four corners: the near plane is where their λ-weighted sum vanishes);
 * v_lambda = the corner's barycentric unit vector (perspective-correct interpolation
 * gives λ_in, exact on the face); flat λ of the eye (λ_in - λ_eye is the ray's
 * direction in λ; orthographic: minus the direction), the tetrahedron's 20 Bernstein
 * entries and its upload id.
 */

void main()
{
  int m = corner_id >> 2;
  int corner = corner_id & 3;
  int id;
  vec4 unit = vec4(equal(ivec4(0, 1, 2, 3), ivec4(corner))); /* the corner's λ */
#ifdef NEAR_FACES
  vec3 V[4];
  vec4 c[4];
  bool near = project_tet(m, id, V, c);
  gl_Position = near ? c[corner] : vec4(2.0, 2.0, 2.0, 1.0);
  v_near_d = vec4(c[0].z + c[0].w, c[1].z + c[1].w, c[2].z + c[2].w, c[3].z + c[3].w);
#else
  /* only this invocation's corner (one position fetched and projected, not four),
   * its vertex index picked without indexing by a variable */
  id = fetch_draw_id(m);
  gl_Position = mvp * vec4(fetch_position(int(dot(vec4(fetch_tet(id)), unit))), 1.0);
#endif
  vec4 e = params.eye;
  vec3 v0;
  mat3 Einv;
  fetch_lambda_map(id, v0, Einv);
  vec3 l = Einv * (e.xyz - e.w * v0);
  v_lambda_eye = vec4(e.w - l.x - l.y - l.z, l);
  v_lambda = unit;
  fetch_bernstein(id, v_s0, v_s1, v_s2, v_s3, v_s4);
  v_tet = id;
}
