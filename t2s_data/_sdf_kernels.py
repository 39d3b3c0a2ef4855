"""Compiled kernels of the T-SDF: BVH closest-triangle distance and exact winding numbers on a grid.

Notation: a grid of R^3 points p_ijk = origin + (i, j, k) * h, index order [x, y, z].

Distance: exact point-to-triangle distance (Ericson, Real-Time Collision Detection 5.1.5) found
through a bounding-volume hierarchy traversed once per packet of neighbouring grid points, each
point seeded by its neighbours' closest triangles, and capped at the truncation (anything farther
is clamped anyway).

Sign: the generalized winding number w(p) = sum_t Omega_t(p) / 4pi (Jacobson et al. 2013),
computed exactly without evaluating every triangle at every point:
  1. close the mesh M with a cone C over each connected component of its boundary 1-cycle, so
     M + C has no boundary and w_{M+C} is an integer, constant between crossings of the surface;
  2. w_{M+C} on every grid point from signed ray crossings along +z columns (Sunday's winding
     test on the xy projection of each triangle, edge predicates evaluated in a canonical vertex
     order, so shared edges cancel exactly and every column sums to zero);
  3. w_M = w_{M+C} - w_C, where w_C is summed from the cap triangles' solid angles, skipping
     groups of cap components (a tree) whose bound A / (4 pi (r - R)^2) cannot move the point
     across w = 1/2.
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import njit, prange

LEAF_SIZE = 4
WINDING_SLOTS = 1 << 22
"""column_winding: at most this many crossing records (13 bytes each) before it counts the crossings first"""
PACKET = (4, 4, 2)
"""grid points per BVH traversal along x, y, z"""


# ----------------------------------------------------------------------------- BVH


@njit(cache=True)
def _select_segment(order, s, c, kth, points, axis):
    """Reorder order[s:s+c] (indices into points) so that its first kth items have the kth smallest
    points[:, axis] (ties either way): a median split without sorting (quickselect, Hoare partition
    about a median-of-three pivot; deterministic)."""
    lo = s
    hi = s + c - 1
    target = s + kth
    while hi > lo:
        mid = (lo + hi) // 2
        a, b, d = points[order[lo], axis], points[order[mid], axis], points[order[hi], axis]
        pivot = max(min(a, b), min(max(a, b), d))
        i = lo
        j = hi
        while i <= j:
            while points[order[i], axis] < pivot:
                i += 1
            while points[order[j], axis] > pivot:
                j -= 1
            if i <= j:
                order[i], order[j] = order[j], order[i]
                i += 1
                j -= 1
        if target <= j:
            hi = j
        elif target >= i:
            lo = i
        else:
            break


@njit(cache=True)
def _split_node(order, points, axis, node, n_nodes, start, count, left, right, stack, sp):
    """Median split of a tree node: its lower half along ``axis`` first, add two children, push them.

    Returns (n_nodes, sp).
    """
    s, c = start[node], count[node]
    half = c // 2
    _select_segment(order, s, c, half, points, axis)
    a, b = n_nodes, n_nodes + 1
    start[a], count[a] = s, half
    start[b], count[b] = s + half, c - half
    left[node], right[node] = a, b
    stack[sp] = a
    stack[sp + 1] = b
    return n_nodes + 2, sp + 2


@njit(cache=True)
def build_bvh(tri):
    """BVH over triangles. tri : (F, 3, 3) float64.

    Returns (lo (n,3), hi (n,3), left (n,), right (n,), start (n,), count (n,), order (F,)),
    children -1 for leaves; a leaf holds triangles order[start:start+count].
    """
    F = tri.shape[0]
    cen = np.empty((F, 3))
    tlo = np.empty((F, 3))
    thi = np.empty((F, 3))
    for t in range(F):
        for d in range(3):
            a, b, c = tri[t, 0, d], tri[t, 1, d], tri[t, 2, d]
            tlo[t, d] = min(a, b, c)
            thi[t, d] = max(a, b, c)
            cen[t, d] = (a + b + c) / 3.0
    max_nodes = 2 * F + 1
    lo = np.empty((max_nodes, 3))
    hi = np.empty((max_nodes, 3))
    left = np.full(max_nodes, -1, np.int64)
    right = np.full(max_nodes, -1, np.int64)
    start = np.zeros(max_nodes, np.int64)
    count = np.zeros(max_nodes, np.int64)
    order = np.arange(F)
    stack = np.empty(max_nodes, np.int64)
    n_nodes = 1
    start[0] = 0
    count[0] = F
    sp = 0
    stack[sp] = 0
    sp += 1
    while sp > 0:
        sp -= 1
        node = stack[sp]
        s, c = start[node], count[node]
        for d in range(3):
            lo[node, d] = np.inf
            hi[node, d] = -np.inf
        clo = np.full(3, np.inf)
        chi = np.full(3, -np.inf)
        for q in range(s, s + c):
            t = order[q]
            for d in range(3):
                lo[node, d] = min(lo[node, d], tlo[t, d])
                hi[node, d] = max(hi[node, d], thi[t, d])
                clo[d] = min(clo[d], cen[t, d])
                chi[d] = max(chi[d], cen[t, d])
        if c <= LEAF_SIZE:
            continue
        axis = 0
        if chi[1] - clo[1] > chi[axis] - clo[axis]:
            axis = 1
        if chi[2] - clo[2] > chi[axis] - clo[axis]:
            axis = 2
        n_nodes, sp = _split_node(order, cen, axis, node, n_nodes, start, count, left, right, stack, sp)
    return lo[:n_nodes], hi[:n_nodes], left[:n_nodes], right[:n_nodes], start[:n_nodes], count[:n_nodes], order


@njit(cache=True, inline="always")
def _box_dist2(px, py, pz, lo, hi, node):
    d = 0.0
    v = lo[node, 0] - px
    if v > 0:
        d += v * v
    else:
        v = px - hi[node, 0]
        if v > 0:
            d += v * v
    v = lo[node, 1] - py
    if v > 0:
        d += v * v
    else:
        v = py - hi[node, 1]
        if v > 0:
            d += v * v
    v = lo[node, 2] - pz
    if v > 0:
        d += v * v
    else:
        v = pz - hi[node, 2]
        if v > 0:
            d += v * v
    return d


@njit(cache=True)
def point_triangle_dist2(px, py, pz, tri, t):
    """Squared distance from p to triangle t (Ericson's closest-point regions)."""
    ax, ay, az = tri[t, 0, 0], tri[t, 0, 1], tri[t, 0, 2]
    bx, by, bz = tri[t, 1, 0], tri[t, 1, 1], tri[t, 1, 2]
    cx, cy, cz = tri[t, 2, 0], tri[t, 2, 1], tri[t, 2, 2]
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return apx * apx + apy * apy + apz * apz
    bpx, bpy, bpz = px - bx, py - by, pz - bz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return bpx * bpx + bpy * bpy + bpz * bpz
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        qx, qy, qz = apx - v * abx, apy - v * aby, apz - v * abz
        return qx * qx + qy * qy + qz * qz
    cpx, cpy, cpz = px - cx, py - cy, pz - cz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return cpx * cpx + cpy * cpy + cpz * cpz
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        qx, qy, qz = apx - w * acx, apy - w * acy, apz - w * acz
        return qx * qx + qy * qy + qz * qz
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        qx = bpx - w * (cx - bx)
        qy = bpy - w * (cy - by)
        qz = bpz - w * (cz - bz)
        return qx * qx + qy * qy + qz * qz
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    qx = apx - abx * v - acx * w
    qy = apy - aby * v - acy * w
    qz = apz - abz * v - acz * w
    return qx * qx + qy * qy + qz * qz


@njit(cache=True, inline="always")
def _interval_gap2(lo_a, hi_a, lo_b, hi_b):
    """Squared gap between intervals [lo_a, hi_a] and [lo_b, hi_b] (0 if they overlap)."""
    if lo_b > hi_a:
        return (lo_b - hi_a) * (lo_b - hi_a)
    if lo_a > hi_b:
        return (lo_a - hi_b) * (lo_a - hi_b)
    return 0.0


@njit(cache=True, parallel=True)
def grid_distance(tri, lo, hi, left, right, start, count, order, origin, h, R, cap):
    """Unsigned distance (R,R,R) float64 from every grid point to the mesh, capped at ``cap``.

    Points are processed in packets of PACKET = (SA, SB, SC) points: one BVH traversal per packet,
    pruned by the box-to-box distance against the packet's largest current bound; at a leaf only the
    points to which the leaf's box is closer than their own bound go on, and each of them tests a
    triangle only if the triangle's box is closer than that bound. Each point
    starts from the closest triangles of its slot in the previous packet along z and along y.
    Every value is the exact minimum over triangles, whatever the packet size or thread count.
    """
    SA, SB, SC = PACKET
    M = SA * SB * SC
    PA, PB, PC = (R + SA - 1) // SA, (R + SB - 1) // SB, (R + SC - 1) // SC
    out = np.empty((R, R, R))
    cap2 = cap * cap
    F = tri.shape[0]
    tlo = np.empty((F, 3))
    thi = np.empty((F, 3))
    for t in range(F):
        for d in range(3):
            tlo[t, d] = min(tri[t, 0, d], tri[t, 1, d], tri[t, 2, d])
            thi[t, d] = max(tri[t, 0, d], tri[t, 1, d], tri[t, 2, d])
    for pa in prange(PA):
        stack = np.empty(256, np.int64)
        P = np.empty((M, 3))
        idx = np.empty((M, 3), np.int64)
        slot_of = np.empty(M, np.int64)
        best = np.empty(M)
        best_t = np.empty(M, np.int64)
        surv = np.empty(M, np.int64)  # the packet's points a leaf's box may improve
        slot_a = np.empty(M, np.int64)  # each point's position in the packet along x, y, z
        slot_b = np.empty(M, np.int64)
        slot_c = np.empty(M, np.int64)
        ax_x = np.empty(SA)  # the packet's coordinates along each axis
        ax_y = np.empty(SB)
        ax_z = np.empty(SC)
        gx = np.empty(SA)  # squared gaps of a leaf's box along each axis
        gy = np.empty(SB)
        gz = np.empty(SC)
        seed_y = np.full((PC, M), -1, np.int64)  # per slot: closest triangle one packet back in y
        for pb in range(PB):
            seed_z = np.full(M, -1, np.int64)  # per slot: closest triangle one packet back in z
            for pc in range(PC):
                n = 0
                for a in range(SA):
                    for b in range(SB):
                        for c in range(SC):
                            i, j, k = SA * pa + a, SB * pb + b, SC * pc + c
                            if i >= R or j >= R or k >= R:
                                continue
                            idx[n, 0], idx[n, 1], idx[n, 2] = i, j, k
                            P[n, 0] = origin[0] + i * h
                            P[n, 1] = origin[1] + j * h
                            P[n, 2] = origin[2] + k * h
                            slot_a[n], slot_b[n], slot_c[n] = a, b, c
                            ax_x[a], ax_y[b], ax_z[c] = P[n, 0], P[n, 1], P[n, 2]
                            slot = (a * SB + b) * SC + c
                            slot_of[n] = slot
                            best[n] = cap2
                            best_t[n] = -1
                            for s in (seed_z[slot], seed_y[pc, slot]):
                                if s >= 0:
                                    d = point_triangle_dist2(P[n, 0], P[n, 1], P[n, 2], tri, s)
                                    if d < best[n]:
                                        best[n] = d
                                        best_t[n] = s
                            n += 1
                # the packet's box (points are generated in increasing i, j, k)
                b0, b1, b2 = P[0, 0], P[0, 1], P[0, 2]
                e0, e1, e2 = P[n - 1, 0], P[n - 1, 1], P[n - 1, 2]
                m0, m1, m2 = 0.5 * (b0 + e0), 0.5 * (b1 + e1), 0.5 * (b2 + e2)
                bound = 0.0
                for q in range(n):
                    bound = max(bound, best[q])
                sp = 1
                stack[0] = 0
                while sp > 0:
                    sp -= 1
                    node = stack[sp]
                    gap = (_interval_gap2(lo[node, 0], hi[node, 0], b0, e0)
                           + _interval_gap2(lo[node, 1], hi[node, 1], b1, e1)
                           + _interval_gap2(lo[node, 2], hi[node, 2], b2, e2))
                    if gap >= bound:
                        continue
                    if left[node] >= 0:  # push the far child first so the near one is popped first
                        near, far = left[node], right[node]
                        if _box_dist2(m0, m1, m2, lo, hi, near) > _box_dist2(m0, m1, m2, lo, hi, far):
                            near, far = far, near
                        stack[sp] = far
                        stack[sp + 1] = near
                        sp += 2
                        continue
                    # the leaf's box against each point first: only the points it may improve test its
                    # triangles (most of a packet's points are farther from a leaf than their own bound)
                    # the box distance is separable over the packet's grid: one gap per axis value
                    for a in range(SA):
                        gx[a] = _interval_gap2(lo[node, 0], hi[node, 0], ax_x[a], ax_x[a])
                    for b in range(SB):
                        gy[b] = _interval_gap2(lo[node, 1], hi[node, 1], ax_y[b], ax_y[b])
                    for c in range(SC):
                        gz[c] = _interval_gap2(lo[node, 2], hi[node, 2], ax_z[c], ax_z[c])
                    ns = 0
                    for q in range(n):
                        if gx[slot_a[q]] + gy[slot_b[q]] + gz[slot_c[q]] < best[q]:
                            surv[ns] = q
                            ns += 1
                    if ns == 0:
                        continue
                    for r in range(start[node], start[node] + count[node]):
                        t = order[r]
                        for u in range(ns):
                            q = surv[u]
                            g = (_interval_gap2(tlo[t, 0], thi[t, 0], P[q, 0], P[q, 0])
                                 + _interval_gap2(tlo[t, 1], thi[t, 1], P[q, 1], P[q, 1])
                                 + _interval_gap2(tlo[t, 2], thi[t, 2], P[q, 2], P[q, 2]))
                            if g >= best[q]:
                                continue
                            d = point_triangle_dist2(P[q, 0], P[q, 1], P[q, 2], tri, t)
                            if d < best[q]:
                                best[q] = d
                                best_t[q] = t
                    bound = 0.0
                    for q in range(n):
                        bound = max(bound, best[q])
                for q in range(n):
                    out[idx[q, 0], idx[q, 1], idx[q, 2]] = math.sqrt(best[q])
                    seed_z[slot_of[q]] = best_t[q]
                    seed_y[pc, slot_of[q]] = best_t[q]
    return out


@njit(cache=True)
def net_cycle(edges, n):
    """Directed edges (k, 2) with opposite copies cancelled: |n_ab - n_ba| copies of the net
    direction of each vertex pair, ordered by (min, max) vertex; self-loops dropped. A counting sort
    by the smaller vertex, then each vertex's (few) pairs sorted by the larger: linear time."""
    k = edges.shape[0]
    start = np.zeros(n + 1, np.int64)
    for e in range(k):
        a, b = edges[e, 0], edges[e, 1]
        if a != b:
            start[min(a, b) + 1] += 1
    for v in range(n):
        start[v + 1] += start[v]
    other = np.empty(start[n], np.int64)
    sign = np.empty(start[n], np.int64)
    fill = start[:n].copy()
    for e in range(k):
        a, b = edges[e, 0], edges[e, 1]
        if a != b:
            lo = min(a, b)
            other[fill[lo]] = max(a, b)
            sign[fill[lo]] = 1 if a < b else -1
            fill[lo] += 1
    for v in range(n):  # each bucket sorted by the larger vertex (insertion sort: buckets are small)
        for q in range(start[v] + 1, start[v + 1]):
            o, sg = other[q], sign[q]
            r = q - 1
            while r >= start[v] and other[r] > o:
                other[r + 1] = other[r]
                sign[r + 1] = sign[r]
                r -= 1
            other[r + 1] = o
            sign[r + 1] = sg
    total = 0
    for pas in range(2):
        if pas == 1:
            out = np.empty((total, 2), np.int64)
            total = 0
        for v in range(n):
            q = start[v]
            while q < start[v + 1]:
                o = other[q]
                net = 0
                while q < start[v + 1] and other[q] == o:
                    net += sign[q]
                    q += 1
                if pas == 1:
                    for c in range(abs(net)):
                        if net > 0:
                            out[total + c, 0] = v
                            out[total + c, 1] = o
                        else:
                            out[total + c, 0] = o
                            out[total + c, 1] = v
                total += abs(net)
    return out


# ----------------------------------------------------------------------------- winding numbers


@njit(cache=True, inline="always")
def _is_left(V, u, v, qx, qy):
    """Orientation of q against edge u->v in the xy plane, evaluated in canonical order."""
    if u < v:
        return (V[v, 0] - V[u, 0]) * (qy - V[u, 1]) - (V[v, 1] - V[u, 1]) * (qx - V[u, 0])
    return -((V[u, 0] - V[v, 0]) * (qy - V[v, 1]) - (V[u, 1] - V[v, 1]) * (qx - V[v, 0]))


@njit(cache=True)
def _edge_wn(V, u, v, qx, qy):
    """Sunday's crossing contribution of edge u->v for the +x ray from q."""
    if V[u, 1] <= qy:
        if V[v, 1] > qy and _is_left(V, u, v, qx, qy) > 0.0:
            return 1
    else:
        if V[v, 1] <= qy and _is_left(V, u, v, qx, qy) < 0.0:
            return -1
    return 0


@njit(cache=True)
def _tri_wn(V, F, t, qx, qy):
    a, b, c = F[t, 0], F[t, 1], F[t, 2]
    return _edge_wn(V, a, b, qx, qy) + _edge_wn(V, b, c, qx, qy) + _edge_wn(V, c, a, qx, qy)


@njit(cache=True)
def _plane_z(V, F, t, qx, qy):
    a, b, c = F[t, 0], F[t, 1], F[t, 2]
    ux, uy, uz = V[b, 0] - V[a, 0], V[b, 1] - V[a, 1], V[b, 2] - V[a, 2]
    vx, vy, vz = V[c, 0] - V[a, 0], V[c, 1] - V[a, 1], V[c, 2] - V[a, 2]
    nx = uy * vz - uz * vy
    ny = uz * vx - ux * vz
    nz = ux * vy - uy * vx
    zmin = min(V[a, 2], V[b, 2], V[c, 2])
    zmax = max(V[a, 2], V[b, 2], V[c, 2])
    if abs(nz) > 0.0:
        z = V[a, 2] - (nx * (qx - V[a, 0]) + ny * (qy - V[a, 1])) / nz
        if z == z:  # not NaN
            return min(max(z, zmin), zmax)
    return 0.5 * (zmin + zmax)


@njit(cache=True, inline="always")
def _xy_box(V, F, t, origin, h, R):
    """(ilo, ihi, jlo, jhi): the grid rows and columns of triangle t's xy box, one voxel outward at
    most (floor / ceil), clipped to the grid."""
    xs = (V[F[t, 0], 0], V[F[t, 1], 0], V[F[t, 2], 0])
    ys = (V[F[t, 0], 1], V[F[t, 1], 1], V[F[t, 2], 1])
    return (max(0, int(math.floor((min(xs) - origin[0]) / h))), min(R - 1, int(math.ceil((max(xs) - origin[0]) / h))),
            max(0, int(math.floor((min(ys) - origin[1]) / h))), min(R - 1, int(math.ceil((max(ys) - origin[1]) / h))))


@njit(cache=True, parallel=True)
def column_winding(V, F, origin, h, R, max_slots=WINDING_SLOTS):
    """Integer winding number (R,R,R) int32 of a closed triangle chain (V, F) on the grid.

    Every edge of (V, F) must be matched by an opposite one (no boundary): then each column's
    signed crossings sum to zero and the count above a point is its winding number.

    Passes: each triangle (in parallel) tests, on each row of its xy box, the columns within a voxel
    of its span there (``_row_columns``), and writes its crossings (column, z, sign) into its own
    slots: one slot per column tested while all triangles together
    hold at most ``max_slots`` columns, else one per crossing after a pass that counts them. The
    crossings are then bucketed by column (a counting sort) and each column (in parallel) is swept
    from the top. The sum above a point does not depend on the order of the crossings: the result
    is that of a serial loop.
    """
    ncol = R * R
    nF = F.shape[0]
    ilo = np.empty(nF, np.int64)
    ihi = np.empty(nF, np.int64)
    jlo = np.empty(nF, np.int64)
    jhi = np.empty(nF, np.int64)
    slots = np.zeros(nF + 1, np.int64)  # columns of each triangle's xy box, then their offsets
    for t in prange(nF):
        ilo[t], ihi[t], jlo[t], jhi[t] = _xy_box(V, F, t, origin, h, R)
        n = 0
        for i in range(ilo[t], ihi[t] + 1):
            a, b = _row_columns(V, F, t, origin[0] + i * h, origin, h, jlo[t], jhi[t])
            n += max(0, b - a + 1)
        slots[t + 1] = n
    one_pass = slots.sum() <= max_slots
    if not one_pass:  # count the crossings first: one record per crossing, not per column tested
        for t in prange(nF):
            n = 0
            for i in range(ilo[t], ihi[t] + 1):
                qx = origin[0] + i * h
                a, b = _row_columns(V, F, t, qx, origin, h, jlo[t], jhi[t])
                for j in range(a, b + 1):
                    if _tri_wn(V, F, t, qx, origin[1] + j * h) != 0:
                        n += 1
            slots[t + 1] = n
    for t in range(nF):
        slots[t + 1] += slots[t]
    rc = np.empty(slots[nF], np.int32)  # column of each crossing, -1 for an unused slot
    rz = np.empty(slots[nF])
    rw = np.empty(slots[nF], np.int8)  # a triangle's crossing: -1 or +1
    for t in prange(nF):
        q = slots[t]
        for i in range(ilo[t], ihi[t] + 1):
            qx = origin[0] + i * h
            a, b = _row_columns(V, F, t, qx, origin, h, jlo[t], jhi[t])
            for j in range(a, b + 1):
                qy = origin[1] + j * h
                wn = _tri_wn(V, F, t, qx, qy)
                if wn != 0:
                    rc[q] = np.int32(i * R + j)
                    rz[q] = _plane_z(V, F, t, qx, qy)
                    rw[q] = wn
                    q += 1
                elif one_pass:
                    rc[q] = -1
                    q += 1
    counts = np.zeros(ncol + 1, np.int64)
    for q in range(rc.shape[0]):
        if rc[q] >= 0:
            counts[rc[q] + 1] += 1
    for c in range(ncol):
        counts[c + 1] += counts[c]
    total = counts[ncol]
    zs = np.empty(total)
    ws = np.empty(total, np.int64)
    fill = counts[:ncol].copy()
    for q in range(rc.shape[0]):
        c = rc[q]
        if c >= 0:
            zs[fill[c]] = rz[q]
            ws[fill[c]] = rw[q]
            fill[c] += 1
    out = np.zeros((R, R, R), np.int32)
    for c in prange(ncol):
        s, e = counts[c], counts[c + 1]
        if e == s:
            continue
        i = c // R
        j = c - i * R
        zc = zs[s:e]
        wc = ws[s:e]
        perm = np.argsort(zc, kind="mergesort")
        # sweep from the top: w(z) = sum of crossings strictly above z
        q = e - s - 1
        acc = 0
        for k in range(R - 1, -1, -1):
            pz = origin[2] + k * h
            while q >= 0 and zc[perm[q]] > pz:
                acc += wc[perm[q]]
                q -= 1
            out[i, j, k] = acc
    return out


@njit(cache=True, inline="always")
def _row_span(V, F, t, qx, eps):
    """(ylo, yhi) of the xy projection of triangle t on the line x = qx, widened by every vertex
    within eps of that line (a near-degenerate edge along the line counts whole); ylo > yhi where
    the triangle misses the line."""
    ylo = np.inf
    yhi = -np.inf
    for e in range(3):
        a = F[t, e]
        b = F[t, (e + 1) % 3]
        xa, ya, xb, yb = V[a, 0], V[a, 1], V[b, 0], V[b, 1]
        if abs(xa - qx) <= eps:
            ylo = min(ylo, ya)
            yhi = max(yhi, ya)
        if (xa - qx) * (xb - qx) < 0.0:
            y = ya + (qx - xa) * (yb - ya) / (xb - xa)
            ylo = min(ylo, y)
            yhi = max(yhi, y)
    return ylo, yhi


@njit(cache=True, inline="always")
def _row_columns(V, F, t, qx, origin, h, jb0, jb1):
    """(jlo, jhi): the columns of the row x = qx within a voxel of triangle t's span on it
    (``_row_span``, with vertices within 1e-9 h of the row on it), inside the columns jb0..jb1 of
    its xy box; all of those where the triangle misses the row by a hair (a crossing there is the
    predicates' to decide)."""
    ylo, yhi = _row_span(V, F, t, qx, 1e-9 * h)
    if ylo > yhi:
        return jb0, jb1
    return (max(jb0, int(math.floor((ylo - origin[1]) / h)) - 1),
            min(jb1, int(math.ceil((yhi - origin[1]) / h)) + 1))


@njit(cache=True, parallel=True)
def cone_crossings(V, Fc, comp_start, is_cone, origin, h, R):
    """The crossings of the grid's columns with the cone cap triangles, per column: (counts (R*R+1,),
    z (n,), signed crossing (n,), component (n,)), column c's in [counts[c], counts[c + 1]), in the
    order of the cap rows. Rows of columns in parallel: each tests only the triangles whose x range
    holds it, and of each only the columns within a voxel of its span on the row (``_row_span``);
    ``_tri_wn`` decides every crossing."""
    ncol = R * R
    nt = Fc.shape[0]
    comp = np.full(nt, -1, np.int64)
    for m in range(comp_start.shape[0] - 1):
        if is_cone[m]:
            for t in range(comp_start[m], comp_start[m + 1]):
                comp[t] = m
    rcount = np.zeros(R + 1, np.int64)
    ilo = np.zeros(nt, np.int64)
    ihi = np.full(nt, -1, np.int64)
    jlo = np.zeros(nt, np.int64)
    jhi = np.full(nt, -1, np.int64)
    for t in range(nt):
        if comp[t] < 0:
            continue
        ilo[t], ihi[t], jlo[t], jhi[t] = _xy_box(V, Fc, t, origin, h, R)
        for i in range(ilo[t], ihi[t] + 1):
            rcount[i + 1] += 1
    for i in range(R):
        rcount[i + 1] += rcount[i]
    rtri = np.empty(rcount[R], np.int64)
    rfill = rcount[:R].copy()
    for t in range(nt):
        for i in range(ilo[t], ihi[t] + 1):
            rtri[rfill[i]] = t
            rfill[i] += 1
    counts = np.zeros(ncol + 1, np.int64)
    for pas in range(2):
        if pas == 1:
            for c in range(ncol):
                counts[c + 1] += counts[c]
            fill = counts[:ncol].copy()
            zs = np.empty(counts[ncol])
            ws = np.empty(counts[ncol], np.int64)
            ms = np.empty(counts[ncol], np.int64)
        for i in prange(R):
            qx = origin[0] + i * h
            for r in range(rcount[i], rcount[i + 1]):
                t = rtri[r]
                a, b = _row_columns(V, Fc, t, qx, origin, h, jlo[t], jhi[t])
                for j in range(a, b + 1):
                    qy = origin[1] + j * h
                    wn = _tri_wn(V, Fc, t, qx, qy)
                    if wn != 0:
                        c = i * R + j
                        if pas == 0:
                            counts[c + 1] += 1
                        else:
                            zs[fill[c]] = _plane_z(V, Fc, t, qx, qy)
                            ws[fill[c]] = wn
                            ms[fill[c]] = comp[t]
                            fill[c] += 1
    return counts, zs, ws, ms


@njit(cache=True, inline="always")
def _vos_terms(px, py, pz, V, a, b, c):
    """(det, den) of triangle (a, b, c) seen from p: its signed solid angle is 2 atan2(det, den)
    (Van Oosterom & Strackee 1983)."""
    ax, ay, az = V[a, 0] - px, V[a, 1] - py, V[a, 2] - pz
    bx, by, bz = V[b, 0] - px, V[b, 1] - py, V[b, 2] - pz
    cx, cy, cz = V[c, 0] - px, V[c, 1] - py, V[c, 2] - pz
    la = math.sqrt(ax * ax + ay * ay + az * az)
    lb = math.sqrt(bx * bx + by * by + bz * bz)
    lc = math.sqrt(cx * cx + cy * cy + cz * cz)
    det = ax * (by * cz - bz * cy) - ay * (bx * cz - bz * cx) + az * (bx * cy - by * cx)
    den = la * lb * lc + (ax * bx + ay * by + az * bz) * lc + (ax * cx + ay * cy + az * cz) * lb + (bx * cx + by * cy + bz * cz) * la
    return det, den


@njit(cache=True, inline="always")
def _solid_angle(px, py, pz, V, a, b, c):
    """Signed solid angle of triangle (a, b, c) seen from p (Van Oosterom & Strackee 1983)."""
    det, den = _vos_terms(px, py, pz, V, a, b, c)
    return 2.0 * math.atan2(det, den)


@njit(cache=True, inline="always")
def _rescaled(zr, zi):
    """(zr, zi) times 1e+-200 where its size leaves [1e-200, 1e200]: the argument, all a product sum
    needs, is unchanged, and long products neither under- nor overflow."""
    m = abs(zr) + abs(zi)
    if m < 1e-200:
        return zr * 1e200, zi * 1e200
    if m > 1e200:
        return zr * 1e-200, zi * 1e-200
    return zr, zi


@njit(cache=True, inline="always")
def _times_upper(zr, zi, re, im):
    """(zr + i zi)(re + i im) for im >= 0, rescaled, and 1 where the product passed the positive real
    axis from below (its argument in [0, 2 pi) wrapped: a whole turn), else 0."""
    lower = zi < 0.0 or (zi == 0.0 and zr < 0.0)
    nr, ni = zr * re - zi * im, zr * im + zi * re
    turned = 1 if lower and (ni > 0.0 or (ni == 0.0 and nr > 0.0)) else 0
    nr, ni = _rescaled(nr, ni)
    return nr, ni, turned


@njit(cache=True)
def _solid_angle_sum(px, py, pz, V, Fc, s, e):
    """Sum of the signed solid angles of the triangles Fc[s:e] seen from p, as one complex product.

    Each solid angle is 2 atan2(det, den) (``_solid_angle``), so their sum is twice the argument of
    the product of the numbers den + i det, counting the turns: each factor turns the running
    product by less than half a turn, so it passes the negative real axis (a turn, +-1) exactly when
    it moves counter-clockwise from the closed upper half-plane into the lower one, or clockwise the
    other way. Factors on the negative real axis (p in a triangle's plane and inside it) add +-pi
    apart; den = det = 0 adds nothing, as atan2 does. One atan2 for the whole sum."""
    zr = 1.0
    zi = 0.0
    turns = 0
    half = 0.0
    for t in range(s, e):
        det, den = _vos_terms(px, py, pz, V, Fc[t, 0], Fc[t, 1], Fc[t, 2])
        if det == 0.0:
            if den < 0.0:
                half += math.copysign(math.pi, det)
            continue
        upper = zi >= 0.0
        zr, zi = zr * den - zi * det, zr * det + zi * den
        if det > 0.0 and upper and zi < 0.0:
            turns += 1
        elif det < 0.0 and not upper and zi >= 0.0:
            turns -= 1
        zr, zi = _rescaled(zr, zi)
    return 2.0 * (math.atan2(zi, zr) + 2.0 * math.pi * turns + half)


WALL_GROUP = 64
"""boundary edges per group of the wall bounds (consecutive edges of one boundary component; 64 measured
1.2-1.6x faster than 8 on the open benchmark set: fewer anchors to keep and fewer atan2s per edge)"""
FAR_BOUND = 0.02
"""a cap component whose far-field bound over a column is at most this is left unevaluated there..."""
FAR_BUDGET = 0.25
"""... as long as the bounds left so summed stay below this (the uncertainty U of the column)"""
WALL_RESID = 0.02 * 4.0 * math.pi
"""summed width (steradians) of the wall bounds below which an anchor evaluates no further group"""
FAR_SLAB = 8
"""grid points per z slab of a column for the far components' bounds"""
ZIP_BOUND = 0.02
"""a near zipper component whose bound A / (4 pi (d - radius)^2) at a grid point is at most this is
left unevaluated at that point..."""
ZIP_BUDGET = 0.1
"""... as long as the point's zipper bounds so summed (its own uncertainty) stay below this"""


@njit(cache=True, inline="always")
def _zip_bound(px, py, pz, apex, radius, area, m, inv4pi, dm):
    """Bound of zipper component m's winding number at p: its far-field bound (``_slab_bound``), or
    A / (4 pi dm^2) where dm > 0 is a lower bound of the distance from p to its triangles (each point of a
    zipper triangle lies within the snap offset of the mesh: dm = the point's distance to the mesh minus it)."""
    b = _slab_bound(px, py, pz, pz, apex, radius, area, m, inv4pi)
    if dm > 0.0:
        b = min(b, area[m] * inv4pi / (dm * dm) * (1.0 + 1e-9))
    return b


@njit(cache=True)
def _zip_deferred_exact(px, py, pz, V, Fc, comp_start, apex, radius, area, order, nfar, K, is_cone, w, dm, zall):
    """w minus the exact winding numbers of the near zipper components left to a bound at p (the
    same choices as in ``open_winding_sign``'s base loop, replayed in the same order; all of them
    where zall, the point's zippers left to one bound on their summed area)."""
    inv4pi = 1.0 / (4.0 * math.pi)
    u = 0.0
    for q in range(nfar, K):
        m = order[q]
        if is_cone[m]:
            continue
        if not zall:
            bk = _zip_bound(px, py, pz, apex, radius, area, m, inv4pi, dm)
            if not (bk <= ZIP_BOUND and u + bk <= ZIP_BUDGET):
                continue
            u += bk
        w -= _solid_angle_sum(px, py, pz, V, Fc, comp_start[m], comp_start[m + 1]) * inv4pi
    return w


@njit(cache=True, inline="always")
def _wall_terms(px, py, pz, V, u, v):
    """(det, den) of the wall hanging from edge u->v down to z = -inf, oriented as (v, u, -z): its
    solid angle is 2 atan2(det, den)."""
    ax, ay, az = V[v, 0] - px, V[v, 1] - py, V[v, 2] - pz
    bx, by, bz = V[u, 0] - px, V[u, 1] - py, V[u, 2] - pz
    la = math.sqrt(ax * ax + ay * ay + az * az)
    lb = math.sqrt(bx * bx + by * by + bz * bz)
    det = -(ax * by - ay * bx)
    den = la * lb + (ax * bx + ay * by + az * bz) - az * lb - bz * la
    return det, den


@njit(cache=True, inline="always")
def _wall(px, py, pz, V, u, v):
    """Solid angle of the wall hanging from edge u->v down to z = -inf, oriented as (v, u, -z)."""
    det, den = _wall_terms(px, py, pz, V, u, v)
    return 2.0 * math.atan2(det, den)


@njit(cache=True)
def _walls_of_group(px, py, pz, V, Fc, s, e):
    """Sums of the positive and of the negative (as a magnitude) wall solid angles of cap rows s:e.

    A wall's solid angle is 2 atan2(det, den) (``_wall``). Instead of one atan2 per wall, the
    angles of each sign are summed as the argument of the product of the complex numbers
    den + i |det| (each argument in (0, pi]), counting the turns: a factor moves the running
    product counter-clockwise by less than a half turn, so it completes a turn exactly when it
    moves from the lower half-plane to the upper one. One atan2 per sign and group."""
    det = np.empty(e - s)
    den = np.empty(e - s)
    for t in range(s, e):
        det[t - s], den[t - s] = _wall_terms(px, py, pz, V, Fc[t, 2], Fc[t, 1])
    return _angle_sums(det, den, 0, e - s, 0)


@njit(cache=True)
def _column_wall_parts(px, py, V, Fc, s, e, xy):
    """The parts of ``_wall_terms`` that do not depend on the height, for the column (px, py) and
    cap rows s:e, into xy[:, t] = (|a|^2, |b|^2, a.b, det, z of a, z of b) (a, b: the xy offsets of
    the edge's ends v, u), in ``_wall_terms``' order of operations. Returns the smallest and the
    largest squared xy distance (r2min, r2max) of the edges from the column, in the same pass."""
    r2min = np.inf
    r2max = 0.0
    for t in range(s, e):
        u, v = Fc[t, 2], Fc[t, 1]
        ax, ay = V[v, 0] - px, V[v, 1] - py
        bx, by = V[u, 0] - px, V[u, 1] - py
        a2 = ax * ax + ay * ay
        b2 = bx * bx + by * by
        xy[0, t] = a2
        xy[1, t] = b2
        xy[2, t] = ax * bx + ay * by
        xy[3, t] = -(ax * by - ay * bx)
        xy[4, t] = V[v, 2]
        xy[5, t] = V[u, 2]
        ex, ey = bx - ax, by - ay
        L2 = ex * ex + ey * ey
        tt = min(1.0, max(0.0, -(ax * ex + ay * ey) / L2)) if L2 > 0 else 0.0
        qx, qy = ax + tt * ex, ay + tt * ey
        r2min = min(r2min, qx * qx + qy * qy)
        r2max = max(r2max, a2, b2)
    return r2min, r2max


@njit(cache=True)
def _walls_of_group_at(pz, xy, s, e, den):
    """``_walls_of_group`` at height pz of the column whose ``_column_wall_parts`` are xy: the same
    sums, to the bit, without recomputing the height-free parts; the walls' den first (a loop the
    compiler vectorises), then the products. den: scratch of at least e - s."""
    for t in range(s, e):
        az = xy[4, t] - pz
        bz = xy[5, t] - pz
        la = math.sqrt(xy[0, t] + az * az)
        lb = math.sqrt(xy[1, t] + bz * bz)
        den[t - s] = la * lb + (xy[2, t] + az * bz) - az * lb - bz * la
    return _angle_sums(xy[3], den, s, e, s)


@njit(cache=True)
def _angle_sums(det, re, s, e, off):
    """Twice the summed arguments of the numbers re[t - off] + i det[t], t in s:e: (those with
    det > 0, or det = 0 and re < 0, an argument of pi; those with det < 0, as a magnitude). As in
    ``_walls_of_group``: one product of the numbers re + i |det| per sign with its turns counted,
    one atan2 per sign."""
    pr = 1.0
    pi_ = 0.0
    mr = 1.0
    mi = 0.0
    pt = 0
    mt = 0
    for t in range(s, e):
        d = det[t]
        r = re[t - off]
        if d > 0.0 or (d == 0.0 and r < 0.0):
            pr, pi_, turned = _times_upper(pr, pi_, r, d)
            pt += turned
        elif d < 0.0:
            mr, mi, turned = _times_upper(mr, mi, r, -d)
            mt += turned
    two_pi = 2.0 * math.pi
    ap = math.atan2(pi_, pr)
    if ap < 0.0:
        ap += two_pi
    am = math.atan2(mi, mr)
    if am < 0.0:
        am += two_pi
    return 2.0 * (ap + two_pi * pt), 2.0 * (am + two_pi * mt)


@njit(cache=True)
def _xy_angle_sums(xy, s, e):
    """(sum of the positive, sum of the negative as a magnitude) of the edges' xy angles
    phi = 2 atan2(det, a.b) of cap rows s:e, from their ``_column_wall_parts`` xy: the limits of
    their walls at z = -inf. As in ``_walls_of_group``, one product of the numbers a.b + i |det| per
    sign with its turns counted, and one atan2 per sign (an angle of pi, the column on the edge
    itself, counts as positive)."""
    return _angle_sums(xy[3], xy[2], s, e, 0)


@njit(cache=True, inline="always")
def _wall_elev(rmin, rmax, zlo, zhi, pz):
    """Bounds (lo, hi) of 1 + sin eps over a group's edges seen from height pz of a column.

    A wall hanging from an edge down to -inf, seen from p, covers at each azimuth psi of the edge's
    xy angle (|phi| in all) the directions from straight down up to the elevation eps(psi) of the
    edge point there: its solid angle is the integral of 1 + sin eps over that angle, between
    |phi| (1 + sin eps_min) and |phi| (1 + sin eps_max). The edges' heights lie in [zlo, zhi] and
    their xy distances from the column in [rmin, rmax], which bound tan eps = (z - pz) / r. The
    same factors serve the positive and the negative walls (``_wall_band``)."""
    tmax = zhi - pz
    if tmax >= 0.0:
        smax = 1.0 if rmin <= 0.0 else tmax / math.sqrt(tmax * tmax + rmin * rmin)
    else:
        smax = tmax / math.sqrt(tmax * tmax + rmax * rmax)
    tmin = zlo - pz
    if tmin >= 0.0:
        smin = tmin / math.sqrt(tmin * tmin + rmax * rmax)
    else:
        smin = -1.0 if rmin <= 0.0 else tmin / math.sqrt(tmin * tmin + rmin * rmin)
    return (1.0 + smin) * (1.0 - 1e-12), (1.0 + smax) * (1.0 + 1e-12)


@njit(cache=True, inline="always")
def _wall_band(phi_lo, phi_hi, rmin, rmax, zlo, zhi, pz):
    """Bounds (lo, hi) of a group's summed wall solid angles of one sign at height pz of a column,
    where phi_lo, phi_hi bound the group's summed |phi| of that sign (half its limit at -inf):
    |phi| times ``_wall_elev``'s factors, as the sign kernel forms them."""
    el, eh = _wall_elev(rmin, rmax, zlo, zhi, pz)
    return phi_lo * el, phi_hi * eh + 1e-12


@njit(cache=True)
def build_wall_groups(V, Fc, comp_start, is_cone):
    """Groups of up to WALL_GROUP consecutive boundary edges of one cone component.

    Fc rows (apex, b, a) are the cap triangles of the boundary edges a->b, grouped by component
    (comp_start). Returns group row ranges (G+1,), component (G,), box (G, 6: x, y, z ranges) and the total
    xy-projected length (G,) of each group.
    """
    K = comp_start.shape[0] - 1
    n = 0
    for m in range(K):
        if is_cone[m]:
            n += (comp_start[m + 1] - comp_start[m] + WALL_GROUP - 1) // WALL_GROUP
    gst = np.empty(n + 1, np.int64)
    gcomp = np.empty(n, np.int64)
    box = np.empty((n, 6))
    glen = np.zeros(n)
    g = 0
    for m in range(K):
        s = comp_start[m]
        while is_cone[m] and s < comp_start[m + 1]:
            e = min(s + WALL_GROUP, comp_start[m + 1])
            gst[g] = s
            gcomp[g] = m
            box[g, 0] = np.inf
            box[g, 1] = -np.inf
            box[g, 2] = np.inf
            box[g, 3] = -np.inf
            box[g, 4] = np.inf
            box[g, 5] = -np.inf
            for t in range(s, e):
                for v in (Fc[t, 1], Fc[t, 2]):
                    box[g, 0] = min(box[g, 0], V[v, 0])
                    box[g, 1] = max(box[g, 1], V[v, 0])
                    box[g, 2] = min(box[g, 2], V[v, 1])
                    box[g, 3] = max(box[g, 3], V[v, 1])
                    box[g, 4] = min(box[g, 4], V[v, 2])
                    box[g, 5] = max(box[g, 5], V[v, 2])
                dx = V[Fc[t, 1], 0] - V[Fc[t, 2], 0]
                dy = V[Fc[t, 1], 1] - V[Fc[t, 2], 1]
                glen[g] += math.sqrt(dx * dx + dy * dy)
            g += 1
            s = e
    gend = np.empty(n, np.int64)
    for q in range(n):
        gend[q] = min(gst[q] + WALL_GROUP, comp_start[gcomp[q] + 1])
    return gst[:n], gend, gcomp, box, glen


@njit(cache=True, inline="always")
def _wall_curvature(rmin, tmin):
    """Bound of |d^2/dz^2 (1 + sin eps)| for an edge point at xy distance r >= rmin from the column and
    height offset |t| >= tmin from the point (tan eps = t / r): the second derivative is
    3 r^2 t / (t^2 + r^2)^(5/2), at most 0.8587 / r^2 (at |t| = r / 2) and at most 0.5577 / t^2 (at
    r^2 = 2 t^2 / 3). Rounded up; inf where neither distance bounds it."""
    c = np.inf
    if rmin > 0.0:
        c = 0.859 / (rmin * rmin)
    if tmin > 0.0:
        c = min(c, 0.558 / (tmin * tmin))
    return c


@njit(cache=True)
def _walls_curvature(gb, nG, za, zb):
    """Bound M of |N''| over heights [za, zb] of a column, N = S+ - S- the near groups' wall sums.

    A wall's solid angle is the integral of 1 + sin eps over its edge's xy angle (``_wall_elev``), so
    |N''| is at most each group's summed |phi| (gb[:, 1] + gb[:, 3]) times ``_wall_curvature`` at its
    smallest xy distance gb[:, 4] and at the height offset between [za, zb] and its z range gb[:, 6:8]."""
    M = 0.0
    for q in range(nG):
        tlo = gb[q, 6] - zb
        thi = gb[q, 7] - za
        tmin = 0.0 if tlo <= 0.0 <= thi else min(abs(tlo), abs(thi))
        M += (gb[q, 1] + gb[q, 3]) * _wall_curvature(gb[q, 4], tmin)
    return M


@njit(cache=True)
def _caps_exact(px, py, pz, V, Fc, comp_start, comps, ncomps, w):
    """w minus the exact cap winding numbers of the listed components."""
    inv4pi = 1.0 / (4.0 * math.pi)
    for q in range(ncomps):
        m = comps[q]
        w -= _solid_angle_sum(px, py, pz, V, Fc, comp_start[m], comp_start[m + 1]) * inv4pi
    return w


@njit(cache=True, inline="always")
def _slab_bound(px, py, zlo, zhi, apex, radius, area, m, inv4pi):
    """Far-field bound A / (4 pi (r - radius)^2) of component m over the column segment z in [zlo, zhi]
    (zlo = zhi = pz: the bound at the point p; inf within the component's sphere)."""
    dz = 0.0
    if apex[m, 2] < zlo:
        dz = zlo - apex[m, 2]
    elif apex[m, 2] > zhi:
        dz = apex[m, 2] - zhi
    dx = apex[m, 0] - px
    dy = apex[m, 1] - py
    r = math.sqrt(dx * dx + dy * dy + dz * dz) - radius[m]
    return area[m] * inv4pi / (r * r) if r > 0 else np.inf


@njit(cache=True)
def _far_exact_until(px, py, pz, zlo, zhi, V, Fc, comp_start, apex, radius, area, far, nfar, U, Ukk, slack, w):
    """w minus the exact winding numbers of the far components, largest column bound first,
    stopping as soon as w is farther from 1/2 than the bounds left (their bounds over the point's
    slab [zlo, zhi], which sum to U, plus Ukk, the point's zipper bounds).
    Returns (w, the bounds left: 0 once every far component is summed)."""
    inv4pi = 1.0 / (4.0 * math.pi)
    for q in range(nfar - 1, -1, -1):
        if abs(w - 0.5) > U + Ukk + slack:
            return w, U
        m = far[q]
        w -= _solid_angle_sum(px, py, pz, V, Fc, comp_start[m], comp_start[m + 1]) * inv4pi
        U -= _slab_bound(px, py, zlo, zhi, apex, radius, area, m, inv4pi)
    return w, 0.0


@njit(cache=True, parallel=True)
def open_winding_sign(V, Fc, comp_start, apex, radius, area, is_cone, gst, gend, gcomp, gbox, glen, wint, origin, h, R,
                      dist, zeps):
    """Inside mask (R,R,R) bool of an open mesh: w_M = wint - w_C >= 1/2, decided column by column.

    V, Fc, comp_start: vertices (mesh + apexes) and cap triangles grouped into components; a cone
    component (is_cone) holds rows (apex, b, a) over the snapped boundary edges a->b, the others
    zipper triangles. apex, radius, area: each component's centre, bounding radius and area;
    gst, gend, gcomp, gbox, glen: ``build_wall_groups``; wint: integer winding of mesh + caps;
    dist: each grid point's distance to the mesh (a lower bound where capped), zeps: the snap offset
    (``tsdf.close_with_caps``), so that dist - zeps bounds the distance to every zipper triangle from below.

    A point whose zipper triangles, all of their area at dist - zeps, bound its zipper winding number
    by at most ZIP_BUDGET leaves them all to that bound (most points of a seam split: the strips are thin).
    Per column, a component is *far* if its bound A / (4 pi (r - radius)^2) over the whole column
    is at most FAR_BOUND, while the far bounds summed stay below FAR_BUDGET; it is not evaluated.
    The far bounds are then summed again per slab of FAR_SLAB points (the distance to the slab,
    not to the whole column): U, the uncertainty of a point, is its slab's sum. A near zipper component is summed exactly at the points of the column where
    its own bound A / (4 pi (d - radius)^2) (d: the distance to its centre) exceeds ZIP_BOUND or
    would lift the point's summed zipper bounds Uk above ZIP_BUDGET; elsewhere it adds its bound
    to Uk, the point's own uncertainty beside U.
    A near cone is traded for its walls: the vertical strips hanging from its boundary edges down
    to z = -inf, which span the same boundary, so w_cone = w_walls + (crossings of that cone above
    the point). A wall is planar and vertical, so along a column its solid angle keeps one sign
    and its magnitude only grows as z decreases (from 0 at +inf to twice the edge's xy angle at
    -inf, used as the anchor at -inf for groups near in xy). The positive and negative wall sums
    S+ and S- are therefore monotone in z: exact values at a few anchors bound them at every
    point between, and the sign of points whose interval excludes 1/2 is decided without
    evaluating anything; each group's band (``_wall_band``, ``_wall_elev``: its limit at -inf, z range and edges' xy
    distances) bounds its walls at every height as well, and both bounds are intersected. Between
    two anchors on the grid, the net N = S+ - S- is also smooth (a column that meets no wall), so it
    lies within M (x - a)(b - x) h^2 / 2 of the chord between its anchors' bounds, M a bound of |N''|
    there (``_walls_curvature``): tighter than the monotone bounds where S+ and S- both change but
    their difference little (a loop seen from outside its xy hull). An interval
    with undecided points gets an anchor midway between its
    first and last undecided point; there only the wall groups whose bounds are widest are
    evaluated, until the anchor is decided with a margin (or the summed width is below
    WALL_RESID). A point still within U + Uk of 1/2 after exact walls gets the far components
    summed exactly, largest bound first until it is decided, then its deferred zipper components. A column that passes through the xy projection of a near
    boundary edge (a wall seen edge-on from inside) is summed exactly over every cap.
    """
    inside = np.empty((R, R, R), np.bool_)
    inv4pi = 1.0 / (4.0 * math.pi)
    two_pi = 2.0 * math.pi
    K = apex.shape[0]
    G = gcomp.shape[0]
    z0 = origin[2]
    z1 = origin[2] + (R - 1) * h
    all_comps = np.arange(K)
    slack = 1e-10
    xcount, xz, xw, xm = cone_crossings(V, Fc, comp_start, is_cone, origin, h, R)
    zarea = 0.0  # all zipper triangles' area
    for m in range(K):
        if not is_cone[m]:
            zarea += area[m]
    for i in prange(R):
        # anchors are indexed 0 (z = -inf), k + 1 (grid point k), R + 1 (z = +inf)
        lo_p = np.empty((G, R + 2))
        hi_p = np.empty((G, R + 2))
        lo_m = np.empty((G, R + 2))
        hi_m = np.empty((G, R + 2))
        S4 = np.empty((4, R + 2))  # sums over the groups of lo_p, hi_p, lo_m, hi_m
        bnd = np.empty(K)
        near = np.empty(K, np.bool_)
        far = np.empty(K, np.int64)
        wg = np.empty(G, np.int64)
        width = np.empty(G)
        gb = np.empty((G, 8))  # per near group: |phi| bounds (+ lo, + hi, - lo, - hi), rmin, rmax, zlo, zhi
        Ab = np.empty((4, R))  # per point: the bands summed over the near groups (lo_p, hi_p, lo_m, hi_m)
        base = np.empty(R)
        Uk = np.empty(R)  # per point: the summed bounds of the near zipper components left unevaluated
        dm = np.empty(R)
        zall = np.empty(R, np.bool_)
        nslab = (R + FAR_SLAB - 1) // FAR_SLAB
        Us = np.empty(nslab)  # per slab of the column: the far components' bounds summed
        stack = np.empty(4 * R + 8, np.int64)
        xy = np.empty((6, Fc.shape[0]))  # per cap row: the column's ``_column_wall_parts``
        dscr = np.empty(WALL_GROUP)
        gcol = np.full(G, -1, np.int64)  # per group: the column (j) its parts in xy are for
        px = origin[0] + i * h
        order = np.arange(K)
        for j in range(R):
            py = origin[1] + j * h
            for m in range(K):
                dz = 0.0
                if apex[m, 2] < z0:
                    dz = z0 - apex[m, 2]
                elif apex[m, 2] > z1:
                    dz = apex[m, 2] - z1
                dx = apex[m, 0] - px
                dy = apex[m, 1] - py
                r = math.sqrt(dx * dx + dy * dy + dz * dz) - radius[m]
                bnd[m] = area[m] * inv4pi / (r * r) if r > 0 else np.inf
            # bnd sorted ascending: by insertion from the previous column's order (bounds change little
            # from one column to the next, so this is about linear), a full sort for the first
            if j == 0:
                order = np.argsort(bnd)
            else:
                for q in range(1, K):
                    m = order[q]
                    b = bnd[m]
                    t = q - 1
                    while t >= 0 and bnd[order[t]] > b:
                        order[t + 1] = order[t]
                        t -= 1
                    order[t + 1] = m
            U = 0.0
            nfar = 0
            while nfar < K and bnd[order[nfar]] <= FAR_BOUND and U + bnd[order[nfar]] <= FAR_BUDGET:
                U += bnd[order[nfar]]
                far[nfar] = order[nfar]
                near[order[nfar]] = False
                nfar += 1
            for q in range(nfar, K):
                near[order[q]] = True
            # the far bounds again, per slab of FAR_SLAB points: tighter than over the whole column
            for s in range(nslab):
                Us[s] = 0.0
            for q in range(nfar):
                m = far[q]
                dx = apex[m, 0] - px
                dy = apex[m, 1] - py
                dxy2 = dx * dx + dy * dy
                am = area[m] * inv4pi
                cz = apex[m, 2]
                for s in range(nslab):
                    zlo = origin[2] + s * FAR_SLAB * h
                    zhi = origin[2] + min(R - 1, s * FAR_SLAB + FAR_SLAB - 1) * h
                    dz = max(zlo - cz, 0.0, cz - zhi)
                    r = math.sqrt(dxy2 + dz * dz) - radius[m]
                    Us[s] += am / (r * r)  # r > 0: a far component's bound over the whole column is finite
            # base = wint minus the near cones' crossings above each point, minus the near
            # zipper components' exact winding numbers
            for k in range(R):
                base[k] = wint[i, j, k]
                Uk[k] = 0.0
                dm[k] = dist[i, j, k] - zeps
                zall[k] = False
                if zarea > 0.0 and dm[k] > 0.0:
                    bz = zarea * inv4pi / (dm[k] * dm[k]) * (1.0 + 1e-9)
                    if bz <= ZIP_BUDGET:  # every zipper triangle left to one bound
                        Uk[k] = bz
                        zall[k] = True
            for q in range(nfar, K):
                m = order[q]
                if not is_cone[m]:
                    for k in range(R):
                        if zall[k]:
                            continue
                        pz = origin[2] + k * h
                        bk = _zip_bound(px, py, pz, apex, radius, area, m, inv4pi, dm[k])
                        if bk <= ZIP_BOUND and Uk[k] + bk <= ZIP_BUDGET:
                            Uk[k] += bk  # left to the bound (replayed by _zip_deferred_exact)
                            continue
                        base[k] -= _solid_angle_sum(px, py, pz, V, Fc, comp_start[m], comp_start[m + 1]) * inv4pi
            nG = 0
            bad = False
            for g in range(G):
                if not near[gcomp[g]]:
                    continue
                wg[nG] = g
                dx = max(gbox[g, 0] - px, 0.0, px - gbox[g, 1])
                dy = max(gbox[g, 2] - py, 0.0, py - gbox[g, 3])
                d = math.sqrt(dx * dx + dy * dy)
                fx = max(abs(gbox[g, 0] - px), abs(gbox[g, 1] - px))
                fy = max(abs(gbox[g, 2] - py), abs(gbox[g, 3] - py))
                gb[nG, 4] = d
                gb[nG, 5] = math.sqrt(fx * fx + fy * fy)
                gb[nG, 6] = gbox[g, 4]
                gb[nG, 7] = gbox[g, 5]
                cap = two_pi * (gend[g] - gst[g])
                b = min(2.0 * glen[g] / d, cap) if d > 0 else cap
                if b > 0.1:  # near in xy: the exact limits at -inf, twice each edge's xy angle
                    # with the edges' xy distances from the column, for the bands (tighter than the box's)
                    r2min, r2max = _column_wall_parts(px, py, V, Fc, gst[g], gend[g], xy)
                    gcol[g] = j
                    if d <= 1e-9 and r2min <= 1e-18:  # the column passes (within 1e-9) through an edge
                        bad = True
                    ap, am = _xy_angle_sums(xy, gst[g], gend[g])
                    gb[nG, 4] = max(d, math.sqrt(r2min) * (1.0 - 1e-12))
                    gb[nG, 5] = min(gb[nG, 5], math.sqrt(r2max) * (1.0 + 1e-12))
                    lo_p[nG, 0] = ap * (1.0 - 1e-12)
                    lo_m[nG, 0] = am * (1.0 - 1e-12)
                    hi_p[nG, 0] = ap * (1.0 + 1e-12) + 1e-12
                    hi_m[nG, 0] = am * (1.0 + 1e-12) + 1e-12
                    gb[nG, 0] = 0.5 * lo_p[nG, 0]
                    gb[nG, 1] = 0.5 * hi_p[nG, 0]
                    gb[nG, 2] = 0.5 * lo_m[nG, 0]
                    gb[nG, 3] = 0.5 * hi_m[nG, 0]
                else:
                    lo_p[nG, 0] = 0.0
                    lo_m[nG, 0] = 0.0
                    hi_p[nG, 0] = b
                    hi_m[nG, 0] = b
                    gb[nG, 0] = 0.0
                    gb[nG, 1] = 0.5 * b
                    gb[nG, 2] = 0.0
                    gb[nG, 3] = 0.5 * b
                lo_p[nG, R + 1] = 0.0
                hi_p[nG, R + 1] = 0.0
                lo_m[nG, R + 1] = 0.0
                hi_m[nG, R + 1] = 0.0
                nG += 1
            c = i * R + j
            for q in range(xcount[c], xcount[c + 1]):  # the near cones' crossings above each point
                if near[xm[q]]:
                    zc = xz[q]
                    for k in range(R):
                        if zc > origin[2] + k * h:
                            base[k] -= xw[q]
            if bad:
                for k in range(R):
                    pz = origin[2] + k * h
                    w = _caps_exact(px, py, pz, V, Fc, comp_start, all_comps, K, float(wint[i, j, k]))
                    inside[i, j, k] = w >= 0.5
                continue
            for k in range(R):
                Ab[0, k] = 0.0
                Ab[1, k] = 0.0
                Ab[2, k] = 0.0
                Ab[3, k] = 0.0
            for q in range(nG):
                for k in range(R):
                    pz = origin[2] + k * h
                    el, eh = _wall_elev(gb[q, 4], gb[q, 5], gb[q, 6], gb[q, 7], pz)
                    Ab[0, k] += gb[q, 0] * el
                    Ab[1, k] += gb[q, 1] * eh + 1e-12
                    Ab[2, k] += gb[q, 2] * el
                    Ab[3, k] += gb[q, 3] * eh + 1e-12
            for a in (0, R + 1):
                S4[0, a] = 0.0
                S4[1, a] = 0.0
                S4[2, a] = 0.0
                S4[3, a] = 0.0
                for q in range(nG):
                    S4[0, a] += lo_p[q, a]
                    S4[1, a] += hi_p[q, a]
                    S4[2, a] += lo_m[q, a]
                    S4[3, a] += hi_m[q, a]
            stack[0] = 0
            stack[1] = R + 1
            ns = 2
            while ns > 0:
                ns -= 2
                a = stack[ns]
                b = stack[ns + 1]
                if b - a <= 1:
                    continue
                # S+ and S- do not increase with z: S(b) <= S(x) <= S(a) for a < x < b; between two grid
                # anchors, N = S+ - S- also lies within M (x - a)(b - x) h^2 / 2 of its chord (|N''| <= M)
                chord = 1 <= a and b <= R
                Mh = 0.0
                e0 = 0.0
                nhi_a = nhi_b = nlo_a = nlo_b = 0.0  # the chord's ends: N's bounds at the anchors
                if chord:
                    Mh = _walls_curvature(gb, nG, origin[2] + (a - 1) * h, origin[2] + (b - 1) * h) * (0.5 + 1e-9) * h * h
                    e0 = 1e-12 * (1.0 + S4[1, a] + S4[2, a] + S4[1, b] + S4[2, b])  # rounding of the chord
                    nhi_a, nhi_b = S4[1, a] - S4[2, a], S4[1, b] - S4[2, b]
                    nlo_a, nlo_b = S4[0, a] - S4[3, a], S4[0, b] - S4[3, b]
                first = -1
                last = -1
                for x in range(a + 1, b):
                    c = base[x - 1]
                    u = Us[(x - 1) // FAR_SLAB] + Uk[x - 1]
                    nhi = min(S4[1, a], Ab[1, x - 1]) - max(S4[2, b], Ab[2, x - 1])
                    nlo = max(S4[0, b], Ab[0, x - 1]) - min(S4[3, a], Ab[3, x - 1])
                    if chord:
                        ta = (b - x) / (b - a)
                        tb = (x - a) / (b - a)
                        e = Mh * (x - a) * (b - x) + e0
                        nhi = min(nhi, ta * nhi_a + tb * nhi_b + e)
                        nlo = max(nlo, ta * nlo_a + tb * nlo_b - e)
                    lo = -nhi * inv4pi - slack
                    hi = -nlo * inv4pi + slack
                    if c + lo - u >= 0.5:
                        inside[i, j, x - 1] = True
                    elif c + hi + u < 0.5:
                        inside[i, j, x - 1] = False
                    else:
                        if first < 0:
                            first = x
                        last = x
                if first < 0:
                    continue
                m = (first + last) // 2
                k = m - 1
                pz = origin[2] + k * h
                tot = 0.0
                S4[0, m] = 0.0
                S4[1, m] = 0.0
                S4[2, m] = 0.0
                S4[3, m] = 0.0
                for q in range(nG):  # the bounds inherited from a and b, tightened by the group's band at pz
                    el, eh = _wall_elev(gb[q, 4], gb[q, 5], gb[q, 6], gb[q, 7], pz)
                    lo_p[q, m] = max(lo_p[q, b], gb[q, 0] * el)
                    hi_p[q, m] = min(hi_p[q, a], gb[q, 1] * eh + 1e-12)
                    lo_m[q, m] = max(lo_m[q, b], gb[q, 2] * el)
                    hi_m[q, m] = min(hi_m[q, a], gb[q, 3] * eh + 1e-12)
                    width[q] = (hi_p[q, m] - lo_p[q, m]) + (hi_m[q, m] - lo_m[q, m])
                    tot += width[q]
                    S4[0, m] += lo_p[q, m]
                    S4[1, m] += hi_p[q, m]
                    S4[2, m] += lo_m[q, m]
                    S4[3, m] += hi_m[q, m]
                c = base[k]
                if tot > WALL_RESID:
                    srt = np.argsort(-width[:nG])
                    for qq in range(nG):
                        wl = c - (S4[1, m] - S4[2, m]) * inv4pi - Us[k // FAR_SLAB] - Uk[k]
                        wh = c - (S4[0, m] - S4[3, m]) * inv4pi + Us[k // FAR_SLAB] + Uk[k]
                        if tot <= WALL_RESID or wl - 0.5 >= wh - wl or 0.5 - wh >= wh - wl:
                            break
                        q = srt[qq]
                        g = wg[q]
                        if gcol[g] != j:
                            _column_wall_parts(px, py, V, Fc, gst[g], gend[g], xy)
                            gcol[g] = j
                        sp, sm = _walls_of_group_at(pz, xy, gst[g], gend[g], dscr)
                        S4[0, m] += sp - lo_p[q, m]
                        S4[1, m] += sp - hi_p[q, m]
                        S4[2, m] += sm - lo_m[q, m]
                        S4[3, m] += sm - hi_m[q, m]
                        lo_p[q, m] = sp
                        hi_p[q, m] = sp
                        lo_m[q, m] = sm
                        hi_m[q, m] = sm
                        tot -= width[q]
                wl = c - (S4[1, m] - S4[2, m]) * inv4pi - Us[k // FAR_SLAB] - Uk[k] - slack
                wh = c - (S4[0, m] - S4[3, m]) * inv4pi + Us[k // FAR_SLAB] + Uk[k] + slack
                if wl >= 0.5:
                    inside[i, j, k] = True
                elif wh < 0.5:
                    inside[i, j, k] = False
                else:  # every near wall exactly, then the far caps exactly if still undecided
                    for q in range(nG):
                        if lo_p[q, m] != hi_p[q, m] or lo_m[q, m] != hi_m[q, m]:
                            g = wg[q]
                            if gcol[g] != j:
                                _column_wall_parts(px, py, V, Fc, gst[g], gend[g], xy)
                                gcol[g] = j
                            sp, sm = _walls_of_group_at(pz, xy, gst[g], gend[g], dscr)
                            lo_p[q, m] = sp
                            hi_p[q, m] = sp
                            lo_m[q, m] = sm
                            hi_m[q, m] = sm
                    sp = 0.0
                    sm = 0.0
                    for q in range(nG):
                        sp += lo_p[q, m]
                        sm += lo_m[q, m]
                    S4[0, m] = sp
                    S4[1, m] = sp
                    S4[2, m] = sm
                    S4[3, m] = sm
                    w = c - (sp - sm) * inv4pi
                    u_left = Us[k // FAR_SLAB]
                    if abs(w - 0.5) <= u_left + Uk[k] + slack:
                        s0 = (k // FAR_SLAB) * FAR_SLAB
                        w, u_left = _far_exact_until(px, py, pz, origin[2] + s0 * h, origin[2] + min(R - 1, s0 + FAR_SLAB - 1) * h,
                                                     V, Fc, comp_start, apex, radius, area, far, nfar, u_left, Uk[k],
                                                     slack, w)
                    if abs(w - 0.5) <= u_left + Uk[k] + slack:  # then every far component is summed (u_left = 0)
                        w = _zip_deferred_exact(px, py, pz, V, Fc, comp_start, apex, radius, area, order, nfar, K,
                                                is_cone, w, dm[k], zall[k])
                    inside[i, j, k] = w >= 0.5
                stack[ns] = a
                stack[ns + 1] = m
                stack[ns + 2] = m
                stack[ns + 3] = b
                ns += 4
    return inside


@njit(cache=True, parallel=True)
def winding_numbers(V, F, P):
    """Exact generalized winding number of (V, F) at points P (n,3): brute force, for references."""
    n = P.shape[0]
    out = np.zeros(n)
    for q in prange(n):
        s = 0.0
        for t in range(F.shape[0]):
            s += _solid_angle(P[q, 0], P[q, 1], P[q, 2], V, F[t, 0], F[t, 1], F[t, 2])
        out[q] = s / (4.0 * math.pi)
    return out
