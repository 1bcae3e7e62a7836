"""The CPU side of an upload (shaders/prepare.py), without bpy or a GPU."""

from __future__ import annotations

import numpy as np

from tetraquads.core import quadric as q
from tetraquads.core.bernstein import may_contain_surface
from tetraquads.core.tetraquad import TetraQuad, constant_tetraquad
from tetraquads.shaders.prepare import prepare


def test_prepared_data_is_the_drawn_tets_in_a_local_frame():
    centre = np.array([40.0, -25.0, 10.0])
    tq = constant_tetraquad(q.sphere(centre, 0.6), centre - 1.0, centre + 1.0, n=6, jitter=0.1)
    p = prepare(tq)
    keep = may_contain_surface(tq.vertices, tq.tets, tq.quadrics)
    np.testing.assert_array_equal(p.uploaded_ids, np.flatnonzero(keep))
    assert p.n_tets == tq.n_tets and 0 < p.n_drawn < tq.n_tets
    # the local frame: centred on the box, and back to object space through ``frame``
    np.testing.assert_allclose(p.frame[:3, 3], centre, atol=1e-12)
    back = p.vertices + p.frame[:3, 3]
    np.testing.assert_allclose(back[p.tets], tq.vertices[tq.tets[p.uploaded_ids]], atol=1e-12)
    # texels: one per vertex, three per quadric, one per tet, five Bernstein, three map
    assert p.positions.shape == (p.n_vertices, 4) and p.quadrics.shape == (3 * p.n_vertices, 4)
    assert p.tet_texels.shape == (p.n_drawn, 4) and p.bernstein.shape == (5 * p.n_drawn, 4)
    assert p.lambda_map.shape == (3 * p.n_drawn, 4)
    np.testing.assert_array_equal(p.tet_texels, p.tets)
    # the sphere quadric moved into the local frame: C = 0 on the sphere around the origin
    packed = p.quadrics.reshape(p.n_vertices, 12)[:, :10].astype(np.float64)
    on = np.array([[0.6, 0.0, 0.0]])
    assert abs(q.evaluate(q.unpack(packed[0]), on)[0]) < 1e-5
    assert p.cull_ok and p.culling.sound_from(None)


def test_front_to_back_orders_and_near_tets():
    tq = constant_tetraquad(q.sphere((0, 0, 0), 0.6), n=5)
    p = prepare(tq)
    bucket = p.bucket(np.array([0.1, 1.0, -0.05]))
    assert bucket == (0, 1, 0)
    order = p.front_to_back(bucket)
    assert sorted(order.tolist()) == list(range(p.n_drawn))
    assert np.all(np.diff(p.centroids[order, 1]) >= -1e-12)
    # a near plane z = 0 in the local frame (clip z + w = z): the tets with a vertex below
    mvp = np.eye(4)
    mvp[2] = [0.0, 0.0, 1.0, -1.0]  # clip z = z - 1, w = 1: z + w < 0 where z < 0
    ids = p.near_tets(mvp)
    below = (p.vertices[p.tets][..., 2] < 0).any(axis=1)
    assert set(np.flatnonzero(below)) <= set(ids.tolist())
    assert len(ids) <= below.sum() + max(2, below.sum() // 20)
    verts, pairs = p.edges()
    assert len(np.unique(pairs, axis=0)) == len(pairs) and pairs.max() < len(verts)


def test_nothing_to_draw():
    tq = constant_tetraquad(q.sphere((0, 0, 0), 5.0), n=2)  # the sphere misses the box
    neg = TetraQuad(tq.vertices, tq.tets, tq.quadrics)
    p = prepare(neg)
    assert p.n_drawn == 0 and p.positions is None and p.culling is None
    assert prepare(neg, cull=False).n_drawn == neg.n_tets


def test_smooth_gradient_texels_are_the_cpu_twins(rng):
    """The gradient_nodes and tet_edges texels, read as the resolve pass reads them
    (tetra_frag.glsl smooth_gradient), give core.normals.SmoothGradient of the whole
    TetraQuad on every drawn tet, culled or not, far from the origin or not."""
    from tetraquads.core.normals import SmoothGradient
    from tetraquads.core.tetraquad import TET_EDGES, tet_grid

    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 5, jitter=0.2, seed=3)
    v = v + [30.0, -20.0, 5.0]
    base = q.pack(q.ellipsoid((30.05, -20.0, 4.95), (0.75, 0.6, 0.65)))
    k = base + 0.02 * rng.normal(0, 1, (len(v), 10))
    tq = TetraQuad(v, t, q.unpack(k))
    reference = SmoothGradient.of(tq)
    for cull in (True, False):
        p = prepare(tq, cull=cull)
        vertex_nodes = np.c_[p.positions[:, 3], p.quadrics.reshape(-1, 12)[:, 10:]].astype(np.float64)
        edge_nodes = p.gradient_nodes[:, :3].astype(np.float64)
        # three texels per two tets: the six indices of each tet in turn
        edges = (p.tet_edges.reshape(-1, 6)[: p.n_drawn] + 0.5).astype(np.int64)
        assert len(p.tet_edges) == 3 * ((p.n_drawn + 1) // 2)
        assert edges.min() == 0 and edges.max() == len(p.gradient_nodes) - 1
        lam = rng.dirichlet(np.ones(4), p.n_drawn)
        basis = np.concatenate([lam * (2 * lam - 1), 4 * lam[:, TET_EDGES[:, 0]] * lam[:, TET_EDGES[:, 1]]], axis=1)
        ten = np.concatenate([vertex_nodes[p.tets], edge_nodes[edges]], axis=1)
        gpu_side = np.einsum("pn,pnd->pd", basis, ten)
        expected = reference.at(lam, p.uploaded_ids)
        holds = may_contain_surface(tq.vertices, tq.tets, tq.quadrics)[p.uploaded_ids]
        assert holds.sum() > 100
        scale = np.abs(expected).max()
        np.testing.assert_allclose(gpu_side[holds], expected[holds], atol=1e-5 * scale)
