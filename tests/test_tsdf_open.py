"""Open, many-component meshes (unwelded seams, many holes, shells): exact sign and distance, and the
sdf stage's in-driver start with a lazily started cluster."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from reference import grid_coords, point_triangle_distance

from t2s_data.tsdf import boundary_cycle, close_with_caps, compute_tsdf

TRUNC = 0.2


def _patches(v, f, n, jitter, seed):
    """Faces grouped by the nearest of n random seed points; each patch gets its own jittered vertices."""
    rng = np.random.default_rng(seed)
    cen = v[f].mean(axis=1)
    label = np.argmin(((cen[:, None] - cen[rng.choice(len(f), n, replace=False)][None]) ** 2).sum(-1), axis=1)
    vs, fs, off = [], [], 0
    for p in range(n):
        used, inv = np.unique(f[label == p], return_inverse=True)
        vs.append(v[used] + jitter * rng.standard_normal((len(used), 3)))
        fs.append(inv.reshape(-1, 3) + off)
        off += len(used)
    return np.concatenate(vs), np.concatenate(fs)


def _sheet(nu, nv, fn):
    u, w = np.meshgrid(np.linspace(0, 1, nu), np.linspace(0, 1, nv), indexing="ij")
    p = fn(u, w).reshape(-1, 3)
    idx = np.arange(nu * nv).reshape(nu, nv)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    return p, np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])


def _merge(parts):
    off, vs, fs = 0, [], []
    for v, f in parts:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def _cases():
    s = trimesh.creation.icosphere(3, radius=0.7)
    v, f = np.asarray(s.vertices), np.asarray(s.faces)
    rng = np.random.default_rng(4)
    tubes = _merge([_sheet(33, 12, lambda u, w, r=r: np.stack([r * np.cos(2 * np.pi * u), r * np.sin(2 * np.pi * u),
                                                                 -0.6 + 1.1 * w + 0.1 * r], -1)) for r in (0.3, 0.5, 0.7)])
    bowls = _merge([(v * r, f[(v[f].mean(axis=1)[:, 2]) < 0.7 * r * z]) for r, z in ((1.2, 0.3), (0.8, -0.1))])
    holes = (v, f[~np.isin(np.arange(len(f)), rng.choice(len(f), 120, replace=False))])
    box = trimesh.creation.box(extents=[0.9, 0.9, 0.3]).subdivide().subdivide()
    seat = _sheet(20, 20, lambda u, w: np.stack([u - 0.5, w - 0.5, 0.05 * np.sin(3 * u) - 0.1 + 0 * w], -1))
    legs = [_sheet(17, 6, lambda u, w, x=x, y=y: np.stack([x + 0.05 * np.cos(2 * np.pi * u),
                                                            y + 0.05 * np.sin(2 * np.pi * u), -0.8 + 0.7 * w], -1))
            for x in (-0.4, 0.4) for y in (-0.4, 0.4)]
    cushion = _patches(np.asarray(box.vertices) + [0, 0, 0.1], np.asarray(box.faces), 6, 1e-3, 5)
    return {
        # ShapeNet-like: a single-sided sheet (w near 1/2 all around it), open tubes, a seam-split box
        "chair": _merge([seat, *legs, cushion]),
        "seams": _patches(v, f, 10, 1e-4, 1),  # unwelded UV seams: zipper caps
        "seams-wide": _patches(v, f, 6, 3e-3, 2),  # gaps wider than the snap radius in places
        "holes": holes,
        "tubes": tubes,  # nested open tubes: long boundary loops near every column (walls)
        "bowls": bowls,
        "seams+holes": _patches(*holes, 8, 1e-4, 3),
    }


@pytest.mark.parametrize("name", list(_cases()))
def test_open_mesh_sign_and_distance_everywhere(name):
    igl = pytest.importorskip("igl")
    v, f = _cases()[name]
    assert len(boundary_cycle(f)) > 0
    r = 32
    h = 2.0 / (r - 1)
    t = compute_tsdf(v, f, r, TRUNC)
    P = grid_coords(r).reshape(-1, 3)
    sdf = t.sdf.reshape(-1).astype(np.float64)
    far = np.abs(sdf) > h
    w = igl.winding_number(v.astype(np.float64), f.astype(np.int64), P[far])  # exact, every far voxel
    assert ((w >= 0.5) != (sdf[far] < 0)).sum() == 0, name
    idx = np.random.default_rng(0).choice(len(P), 1500, replace=False)
    want = np.minimum(point_triangle_distance(P[idx], v[f]), TRUNC)
    assert np.abs(np.abs(sdf[idx]) - want).max() < 1e-3 * h


def test_caps_close_the_mesh():
    """mesh + zipper strips + cones has no boundary, and a seam split closes mostly by zippers."""
    v, f = _cases()["seams"]
    _, F_all, Fc, comp_start, centre, radius, area, is_cone, n_edges, offset = close_with_caps(v, f)
    assert len(boundary_cycle(F_all)) == 0
    assert n_edges > 100 and (~is_cone).sum() > 0
    assert comp_start[-1] == len(Fc) and len(centre) == len(radius) == len(area) == len(is_cone) == len(comp_start) - 1
    # the seams cancel after snapping: far fewer cone rows than boundary edges
    assert comp_start[int(is_cone.sum())] < 0.2 * n_edges


@pytest.mark.parametrize("name", ["seams", "seams+holes"])
def test_column_winding_is_the_integer_winding_number_with_either_record_layout(name):
    """The integer winding of mesh + caps from the column crossings (one record per column of each
    triangle's box, or per crossing after a counting pass: ``max_slots=0``) equals the brute-force
    generalized winding number at grid points off the surface."""
    from t2s_data import _sdf_kernels as K
    from t2s_data.tsdf import grid_points

    v, f = _cases()[name]
    V_all, F_all = close_with_caps(v, f)[:2]
    R = 32
    origin, h = grid_points(R)
    w1 = K.column_winding(V_all, F_all, origin, h, R)
    w2 = K.column_winding(V_all, F_all, origin, h, R, 0)
    assert np.array_equal(w1, w2)
    idx = np.random.default_rng(1).choice(R ** 3, 600, replace=False)
    ijk = np.stack(np.unravel_index(idx, (R, R, R)), 1)
    wb = K.winding_numbers(V_all, F_all, origin + ijk * h)
    off = np.abs(wb - np.round(wb)) < 1e-6  # not on the closed surface
    assert off.sum() > 500 and len(np.unique(np.round(wb[off]))) > 1  # inside and outside points
    assert np.array_equal(w1[tuple(ijk[off].T)], np.round(wb[off]).astype(np.int32))


def test_zipper_strips_lie_within_the_offset_and_obey_the_area_bound():
    """The sign kernel leaves a point's zipper strips to A / (4 pi (d - offset)^2) (d: its distance to the
    mesh): every point of a zipper triangle lies within ``offset`` of the mesh, and the strips' exact
    winding number stays within that bound."""
    from t2s_data import _sdf_kernels as K

    for name in ("seams", "seams-wide", "seams+holes"):
        v, f = _cases()[name]
        V_all, _, Fc, comp_start, _, _, area, is_cone, _, offset = close_with_caps(v, f)
        zip_rows = np.arange(comp_start[int(is_cone.sum())], len(Fc))
        assert len(zip_rows) > 0 and 0 < offset < 0.01, name
        T = V_all[Fc[zip_rows]]
        rng = np.random.default_rng(0)
        ab = rng.dirichlet(np.ones(3), len(T))
        on_strip = np.einsum("tk,tkd->td", ab, T)
        assert point_triangle_distance(on_strip, v[f]).max() <= offset * (1 + 1e-9), name
        P = rng.uniform(-0.9, 0.9, (400, 3))
        d = point_triangle_distance(P, v[f])
        w_zip = K.winding_numbers(V_all, np.ascontiguousarray(Fc[zip_rows]), P)
        ok = d > offset
        bound = area[~is_cone].sum() / (4 * np.pi * (d[ok] - offset) ** 2)
        assert ok.sum() > 300 and np.all(np.abs(w_zip[ok]) <= bound), name
        assert np.abs(w_zip[ok]).max() > 0  # the strips are not empty


def test_wall_bands_hold_the_exact_wall_sums():
    """A group's summed walls of each sign at any height lie in its band (``_wall_band``): from its
    xy angles, z range and the edges' xy distances from the column, as the sign kernel uses it."""
    from t2s_data import _sdf_kernels as K

    rng = np.random.default_rng(11)
    tight = 0
    for trial in range(300):
        n = int(rng.integers(1, 70))
        V = np.concatenate([np.zeros((1, 3)), rng.normal(size=(2 * n, 3)) * rng.uniform(0.05, 1.0)])
        Fc = np.stack([np.zeros(n, np.int64), 1 + 2 * np.arange(n), 2 + 2 * np.arange(n)], 1)  # walls of 2k+2 -> 2k+1
        px, py = rng.normal(size=2) * 0.5
        a, b = V[Fc[:, 1], :2] - (px, py), V[Fc[:, 2], :2] - (px, py)
        phi = np.arctan2(-(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), (a * b).sum(1))
        e = b - a
        t = np.clip(-(a * e).sum(1) / (e * e).sum(1), 0, 1)
        rmin = np.linalg.norm(a + t[:, None] * e, axis=1).min()
        rmax = np.sqrt(max((a * a).sum(1).max(), (b * b).sum(1).max()))
        zs = V[1:, 2]
        for pz in rng.uniform(zs.min() - 1, zs.max() + 1, 8):
            sp, sm = K._walls_of_group(px, py, pz, V, Fc, 0, n)
            for (lo_phi, S) in ((phi[phi > 0].sum(), sp), (-phi[phi < 0].sum(), sm)):
                lo, hi = K._wall_band(lo_phi, lo_phi, rmin, rmax, zs.min(), zs.max(), pz)
                assert lo <= S + 1e-9 and S <= hi + 1e-9, (trial, pz, lo, S, hi)
                tight += hi - lo < 0.5 * (2 * lo_phi) + 1e-12
    assert tight > 1000  # the bands are not the trivial [0, 2 |phi|]


def test_walls_stay_within_the_curvature_bound_of_their_chord():
    """Between two heights a < b of a column, the net walls N = S+ - S- of a group lie within
    M (x - a)(b - x) / 2 of the chord through N(a) and N(b), M = ``_walls_curvature``: on random
    groups, and on a ring seen from outside, where the bound is far tighter than the monotone one."""
    from t2s_data import _sdf_kernels as K

    def net(px, py, V, Fc, n, z):
        sp, sm = K._walls_of_group(px, py, z, V, Fc, 0, n)
        return sp - sm, sp, sm

    def gb_of(px, py, V, Fc, n):
        a, b = V[Fc[:, 1], :2] - (px, py), V[Fc[:, 2], :2] - (px, py)
        phi = np.arctan2(-(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), (a * b).sum(1))
        e = b - a
        t = np.clip(-(a * e).sum(1) / (e * e).sum(1), 0, 1)
        gb = np.zeros((1, 8))
        gb[0, 1], gb[0, 3] = phi[phi > 0].sum(), -phi[phi < 0].sum()
        gb[0, 4] = np.linalg.norm(a + t[:, None] * e, axis=1).min()
        gb[0, 6], gb[0, 7] = V[1:, 2].min(), V[1:, 2].max()
        return gb

    rng = np.random.default_rng(5)
    worst = 0.0
    for trial in range(200):
        n = int(rng.integers(1, 40))
        V = np.concatenate([np.zeros((1, 3)), rng.normal(size=(2 * n, 3)) * rng.uniform(0.05, 1.0)])
        Fc = np.stack([np.zeros(n, np.int64), 1 + 2 * np.arange(n), 2 + 2 * np.arange(n)], 1)
        px, py = rng.normal(size=2) * 0.5
        gb = gb_of(px, py, V, Fc, n)
        za = rng.uniform(V[1:, 2].min() - 1, V[1:, 2].max() + 1)
        zb = za + rng.uniform(0.01, 0.5)
        M = K._walls_curvature(gb, 1, za, zb)
        Na, Nb = net(px, py, V, Fc, n, za)[0], net(px, py, V, Fc, n, zb)[0]
        for x in np.linspace(za, zb, 9)[1:-1]:
            chord = Na + (Nb - Na) * (x - za) / (zb - za)
            err = abs(net(px, py, V, Fc, n, x)[0] - chord)
            e = 0.5 * M * (x - za) * (zb - x)
            assert err <= e + 1e-9, (trial, x, err, e)
            worst = max(worst, err / e if e > 0 else 0.0)
    assert worst > 0.01  # the bound is not vacuous
    # a ring of 64 edges at z = 0, radius 0.5; the column 0.1 outside it, heights 0.2 .. 0.3 above it
    u = 2 * np.pi * np.arange(65) / 64
    ring = np.stack([0.5 * np.cos(u), 0.5 * np.sin(u), 0 * u], 1)
    V = np.concatenate([np.zeros((1, 3)), ring])
    Fc = np.stack([np.zeros(64, np.int64), 2 + np.arange(64), 1 + np.arange(64)], 1)
    px, py = 0.6, 0.0
    gb = gb_of(px, py, V, Fc, 64)
    (Na, spa, sma), (Nb, spb, smb) = net(px, py, V, Fc, 64, 0.2), net(px, py, V, Fc, 64, 0.3)
    monotone = (spa - spb) + (sma - smb)  # the width of S+ - S- at a point between from monotonicity
    chord = 0.5 * K._walls_curvature(gb, 1, 0.2, 0.3) * 0.05 * 0.05
    N = net(px, py, V, Fc, 64, 0.25)[0]
    assert abs(N - 0.5 * (Na + Nb)) <= chord
    assert chord < 0.25 * monotone


def test_column_through_a_boundary_edge():
    """A sheet whose boundary edges lie exactly on grid columns' xy lines (walls seen edge-on)."""
    igl = pytest.importorskip("igl")
    r = 33  # grid points -1 + k / 16
    sheet = _sheet(9, 9, lambda u, w: np.stack([-0.5 + u, -0.5 + w, 0.1 * np.sin(3 * u) * np.cos(2 * w)], -1))
    cup = trimesh.creation.box(extents=[1.0, 1.0, 0.5])
    cup = cup.subdivide().subdivide()
    keep = cup.triangles_center[:, 2] < 0.249  # open top, rim at x, y = +-0.5 (grid lines)
    v, f = _merge([sheet, (np.asarray(cup.vertices) - [0, 0, 0.3], np.asarray(cup.faces)[keep])])
    t = compute_tsdf(v, f, r, TRUNC)
    P = grid_coords(r).reshape(-1, 3)
    sdf = t.sdf.reshape(-1)
    far = np.abs(sdf) > 2.0 / (r - 1)
    w = igl.winding_number(v.astype(np.float64), f.astype(np.int64), P[far])
    assert ((w >= 0.5) != (sdf[far] < 0)).sum() == 0


def test_lazy_cluster_gives_the_same_store(tmp_path, monkeypatch):
    """workers=2: tasks start in the driver; with LAZY_CLUSTER_S = 0 the cluster starts after the
    first task and takes over the rest. The store equals a one-process run's, byte for byte."""
    from test_sdf_stage import assert_same_store

    from t2s_data import runner
    from t2s_data.datasets import DatasetConfig
    from t2s_data.runner import ExecConfig
    from t2s_data.stages.sdf import SdfConfig, run

    ref = tmp_path / "one.zarr"
    run(SdfConfig(dataset="demo", store=ref, data=DatasetConfig(limit=6)), ExecConfig(workers=1, progress=False))
    small = tmp_path / "inline.zarr"  # small run: everything in the driver, no cluster
    res = run(SdfConfig(dataset="demo", store=small, data=DatasetConfig(limit=6)), ExecConfig(workers=2, progress=False))
    assert res.ok == 6
    assert_same_store(small, ref)
    monkeypatch.setattr(runner, "LAZY_CLUSTER_S", 0.0)
    lazy = tmp_path / "lazy.zarr"
    res = run(SdfConfig(dataset="demo", store=lazy, data=DatasetConfig(limit=6)), ExecConfig(workers=2, progress=False))
    assert res.ok == 6 and res.failed == 0
    assert_same_store(lazy, ref)


def test_cluster_saving_weighs_idle_cores():
    """The lazy cluster's rule: it saves the share of the cores the driver's tasks leave idle."""
    from t2s_data.runner import cluster_saving

    assert cluster_saving(0.1, 0.1, 1000, 2) == pytest.approx(50.0)  # one busy core of two: half the time
    assert cluster_saving(0.1, 0.2, 1000, 2) == 0.0  # the kernels already keep both cores busy
    assert cluster_saving(0.1, 0.15, 1000, 4) == pytest.approx(62.5)  # 1.5 of 4 cores busy
    assert cluster_saving(0.1, 0.01, 1000, 2) == pytest.approx(50.0)  # waiting on I/O counts as one core
    assert cluster_saving(0.1, 0.1, 0, 2) == 0.0 and cluster_saving(0.0, 0.0, 10, 2) == 0.0


def test_product_sums_equal_the_per_triangle_sums():
    """The one-atan2 sums (complex products with counted turns) equal the per-triangle sums: on a
    closed sphere around the point (4 pi: two turns), outside it (0), on random soups, for walls."""
    from t2s_data import _sdf_kernels as K

    s = trimesh.creation.icosphere(3, radius=0.7)
    V, F = np.asarray(s.vertices, float), np.asarray(s.faces, np.int64)
    for p, want in (((0.1, -0.2, 0.05), 4 * np.pi), ((0.0, 0.0, 0.69), 4 * np.pi), ((0.9, 0.3, 0.0), 0.0)):
        assert K._solid_angle_sum(*p, V, F, 0, len(F)) == pytest.approx(want, abs=1e-12)
    rng = np.random.default_rng(3)
    for trial in range(200):
        n = int(rng.integers(1, 80))  # up to more than a wall group (WALL_GROUP)
        V = rng.normal(size=(3 * n, 3))
        F = np.arange(3 * n, dtype=np.int64).reshape(n, 3)
        p = rng.normal(size=3) * 0.5
        ref = sum(K._solid_angle(*p, V, F[t, 0], F[t, 1], F[t, 2]) for t in range(n))
        assert K._solid_angle_sum(*p, V, F, 0, n) == pytest.approx(ref, abs=1e-11)
        Fc = np.stack([np.zeros(n, np.int64), F[:, 1], F[:, 2]], 1)  # rows (apex, b, a): the wall of a -> b
        walls = [K._wall(*p, V, Fc[t, 2], Fc[t, 1]) for t in range(n)]
        sp, sm = K._walls_of_group(*p, V, Fc, 0, n)
        assert sp == pytest.approx(sum(o for o in walls if o > 0), abs=1e-11)
        assert sm == pytest.approx(-sum(o for o in walls if o < 0), abs=1e-11)
        # the same sums from the column's height-free parts, to the bit (the sign kernel's path)
        xy = np.empty((6, n))
        K._column_wall_parts(p[0], p[1], V, Fc, 0, n, xy)
        assert K._walls_of_group_at(p[2], xy, 0, n, np.empty(n)) == (sp, sm)
        # and the walls' limits at z = -inf, twice each edge's xy angle, summed per sign
        phi = [2 * np.arctan2(xy[3, t], xy[2, t]) for t in range(n)]
        lp, lm = K._xy_angle_sums(xy, 0, n)
        assert lp == pytest.approx(sum(f for f in phi if f > 0), abs=1e-11)
        assert lm == pytest.approx(-sum(f for f in phi if f < 0), abs=1e-11)


def test_row_spans_hold_every_crossing_of_a_triangle():
    """Each triangle tests, per row of its xy box, only the columns within a voxel of its span on the
    row (``_row_columns``): every column of the box where the exact crossing test fires lies in them,
    also for vertices on grid lines, slivers along a row and triangles that just miss a row."""
    from t2s_data import _sdf_kernels as K

    rng = np.random.default_rng(5)
    R = 17
    origin, h = np.full(3, -1.0), 2.0 / (R - 1)
    g = -1.0 + h * np.arange(R)
    V = rng.uniform(-0.95, 0.95, (240, 3))
    V[:80, 0] = rng.choice(g[1:-1], 80)  # on the rows' lines
    V[60:140, 1] = rng.choice(g[1:-1], 80)  # on the columns' lines
    V[140:160, 0] = rng.choice(g[1:-1], 20) + rng.choice([1e-15, -1e-15, 1e-10], 20)  # a hair off
    F = [rng.choice(240, 3, replace=False) for _ in range(300)]
    x0 = g[8]
    for q in range(40):  # slivers along the row x = x0 and ones that end a hair off it
        y = rng.uniform(-0.9, 0.9, 3)
        off = rng.choice([0.0, 1e-15, -1e-13, 0.2])
        V = np.concatenate([V, [[x0, y[0], 0.1], [x0 + rng.choice([0.0, 1e-15]), y[1], -0.2], [x0 + off, y[2], 0.3]]])
        F.append(len(V) - 3 + np.arange(3))
    F = np.asarray(F, np.int64)
    fired = 0
    for t in range(len(F)):
        xs, ys = V[F[t], 0], V[F[t], 1]
        ilo, ihi = max(0, int(np.floor((xs.min() + 1) / h))), min(R - 1, int(np.ceil((xs.max() + 1) / h)))
        jlo, jhi = max(0, int(np.floor((ys.min() + 1) / h))), min(R - 1, int(np.ceil((ys.max() + 1) / h)))
        for i in range(ilo, ihi + 1):
            qx = origin[0] + i * h
            a, b = K._row_columns(V, F, t, qx, origin, h, jlo, jhi)
            for j in range(jlo, jhi + 1):
                if K._tri_wn(V, F, t, qx, origin[1] + j * h) != 0:
                    fired += 1
                    assert a <= j <= b, (t, i, j, a, b)
    assert fired > 500


def _net_cycle_by_unique(edges, n):
    """The reference: pairs keyed lo * n + hi, signed counts summed per key (np.unique)."""
    e = edges[edges[:, 0] != edges[:, 1]]
    if len(e) == 0:
        return np.zeros((0, 2), np.int64)
    lo, hi = np.minimum(e[:, 0], e[:, 1]), np.maximum(e[:, 0], e[:, 1])
    keys, inv = np.unique(lo * n + hi, return_inverse=True)
    net = np.bincount(inv.reshape(-1), weights=np.where(e[:, 0] < e[:, 1], 1, -1), minlength=len(keys)).astype(np.int64)
    keys, net = keys[net != 0], net[net != 0]
    pairs = np.stack([keys // n, keys % n], 1)
    return np.repeat(np.where(net[:, None] > 0, pairs, pairs[:, ::-1]), np.abs(net), axis=0)


def test_net_cycle_equals_the_unique_reference():
    """The linear-time boundary cycle (counting sort by the smaller vertex) gives the np.unique
    reference's edges, multiplicities and order: on random multigraphs with self-loops, repeated and
    opposite edges, a high-valence fan, and the open test meshes' edges."""
    from t2s_data import _sdf_kernels as K

    rng = np.random.default_rng(8)
    cases = [rng.integers(0, int(rng.integers(1, 30)), (int(rng.integers(0, 400)), 2)) for _ in range(60)]
    cases.append(np.stack([np.zeros(300, np.int64), rng.integers(0, 50, 300)], 1))  # one vertex in 300 pairs
    for v, f in _cases().values():
        cases.append(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]))
    for e in cases:
        e = np.ascontiguousarray(e, np.int64)
        n = int(e.max()) + 1 if len(e) else 1
        want = _net_cycle_by_unique(e, n)
        got = K.net_cycle(e, n)
        assert got.shape == want.shape and np.array_equal(got, want)
    assert sum(len(K.net_cycle(np.ascontiguousarray(e, np.int64), int(e.max()) + 1 if len(e) else 1)) for e in cases) > 1000
