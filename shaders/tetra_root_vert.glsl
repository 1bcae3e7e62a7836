/* Vertex stage of the ROOT pass (shaders/draw.py): the tetrahedra's own faces.
 *
 * Receives: the vertex attribute `corner_id` = 4 m + c (m = position in the draw order,
 * texture `order`; c = the corner, 0..3); an index buffer makes the four faces of each
 * tetrahedron, wound outward, so the rasteriser's back-face culling keeps exactly the
 * faces where the view rays enter (for a convex cell they tile its projection once,
 * like the seed's front triangles); `eye` of the uniform buffer (object space: the eye
 * (x, y, z, 1), or (-d, 0) for an orthographic view along d); textures of
 * tetra_common.glsl and tetra_bernstein.glsl; `mvp`.
 * Emits: gl_Position = the corner's clip position (all four corners at one point, no
 * area, for a tetrahedron crossing the near plane; the NEAR_FACES variant draws only
 * those, clipped by the rasteriser at the near plane, and emits flat the clip z + w of
 * the four corners: the near plane is where their λ-weighted sum vanishes);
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
  vec3 V[4];
  vec4 c[4];
  bool near = project_tet(m, id, V, c);
  vec4 e = params.eye;
  vec3 v0;
  mat3 Einv;
  fetch_lambda_map(id, v0, Einv);
  vec3 l = Einv * (e.xyz - e.w * v0);
  v_lambda_eye = vec4(e.w - l.x - l.y - l.z, l);
  v_lambda = vec4(equal(ivec4(0, 1, 2, 3), ivec4(corner)));
#ifdef NEAR_FACES
  gl_Position = near ? c[corner] : vec4(2.0, 2.0, 2.0, 1.0);
  v_near_d = vec4(c[0].z + c[0].w, c[1].z + c[1].w, c[2].z + c[2].w, c[3].z + c[3].w);
#else
  gl_Position = near ? vec4(2.0, 2.0, 2.0, 1.0) : c[corner];
#endif
  fetch_bernstein(id, v_s0, v_s1, v_s2, v_s3, v_s4);
  v_tet = id;
}
