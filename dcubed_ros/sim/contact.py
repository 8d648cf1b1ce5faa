"""The grid-node physics both MPM programs share (the batched one and the differentiable one): signed
distances to the hand primitives, the contact of a node with a moving primitive, and the domain walls.

Written as Taichi functions without early exits or dynamic indexing of local vectors, so that Taichi's
autodiff can differentiate them (diff_mpm.py) and the forward simulator (mpm.py) runs the very same code.
"""
import numpy as np
import taichi as ti

from ..hand.collision import CAPSULE  # the primitive kinds are the hand model's


# Nodes lighter than this fraction of a particle's mass count as empty. They get B-spline weights of ~1e-9
# and less, so they move no particle noticeably, but v = momentum / mass there is a 0 / 0 whose derivative
# (1 / mass^2) overflows float32 and turned the differentiable simulator's gradients into NaN.
MIN_NODE_MASS_FRACTION = 1e-9


def primitive_reach(kinds, sizes, margin: float, softness: float) -> np.ndarray:
    """Squared radius of a sphere about each primitive's centre beyond which it acts on no node (its
    influence exp(-softness * sdf) is below 0.1 there): the kernels' cheap bounding-sphere test."""
    kinds, sizes = np.asarray(kinds), np.asarray(sizes, np.float64)
    extent = np.where(kinds == CAPSULE, sizes[:, 0] + sizes[:, 1], np.linalg.norm(sizes, axis=1))
    return ((extent + margin + np.log(10.0) / softness) ** 2).astype(np.float32)


@ti.func
def primitive_sdf(kind, size, q):
    """Signed distance and outward normal of a primitive at local point q."""
    d = 0.0
    n = ti.Vector([0.0, 1.0, 0.0])
    if kind == CAPSULE:  # segment along local y from -size[1] to size[1], radius size[0]
        c = ti.Vector([0.0, ti.math.clamp(q[1], -size[1], size[1]), 0.0])
        r = q - c
        rn = r.norm(1e-12)
        d = rn - size[0]
        n = r / rn
    else:  # box with half extents `size`
        qa = ti.abs(q) - size
        outside = ti.max(qa, 0.0)
        on = outside.norm(1e-12)
        inside = ti.min(ti.max(qa[0], ti.max(qa[1], qa[2])), 0.0)
        d = on + inside
        if on > 1e-9:
            n = outside / on * ti.math.sign(q)
        else:  # inside: normal of the nearest face
            axis = 0
            if qa[1] > qa[axis]:
                axis = 1
            if qa[2] > qa[axis]:
                axis = 2
            n = ti.Vector([0.0, 0.0, 0.0])
            for k in ti.static(range(3)):
                if axis == k:
                    n[k] = 1.0 if q[k] >= 0 else -1.0
    return d, n


@ti.func
def primitive_contact(v, xg, R0, t0, R1, t1, kind, size, mu, softness, margin, dt, blend_power: ti.template()):
    """Velocity v of the node at xg after contact with one primitive moving from pose (R0, t0) to (R1, t1)
    during the substep: its velocity relative to the primitive loses the inward normal part and, by Coulomb
    friction mu, some tangential part, blended by the soft influence exp(-softness * sdf).

    The blend acts once per substep, so it is a rate: a node keeps (1 - influence) of its own velocity per
    reference substep, (1 - influence)^blend_power per substep of blend_power reference substeps (`contact_dt`,
    config/profiles.yaml). That keeps the hand's grip on the dough the same whatever the substep count."""
    q = R0.transpose() @ (xg - t0)
    d, n_local = primitive_sdf(kind, size, q)
    d -= margin  # nodes this close already move with the surface (see MPMBatch.__init__)
    influence = ti.min(ti.exp(-d * softness), 1.0)
    out = v
    if d <= 0 or influence > 0.1:
        if ti.static(blend_power != 1.0):
            influence = 1.0 - ti.exp(blend_power * ti.log(ti.max(1.0 - influence, 1e-12)))
        bv = (R1 @ q + t1 - xg) / dt  # the primitive's velocity at the node, exact for rigid motion
        normal = R0 @ n_local
        rel = v - bv
        rel_n = rel.dot(normal)
        new_rel = rel
        if rel_n < 0:  # approaching the surface: drop the normal part, apply friction
            tang = rel - rel_n * normal
            tang_norm = tang.norm(1e-12)
            new_rel = tang * ti.max(1.0 + mu * rel_n / tang_norm, 0.0)
        out = bv + rel * (1.0 - influence) + new_rel * influence
    return out


@ti.func
def walls(v, I, bound, n_grid, sticky_floor):
    """Slip walls `bound` cells thick on every side; a sticky floor stops a node that moves into it."""
    out = v
    for d in ti.static(range(3)):
        if I[d] < bound and out[d] < 0:
            if d == 1 and sticky_floor:
                out = ti.Vector([0.0, 0.0, 0.0])
            else:
                out[d] = 0.0
        if I[d] > n_grid - bound and out[d] > 0:
            out[d] = 0.0
    return out


@ti.func
def bspline_weights(x, inv_dx):
    """Base node, fractional offset and quadratic B-spline weights of a particle at x."""
    Xp = x * inv_dx
    base = ti.cast(Xp - 0.5, ti.i32)
    fx = Xp - ti.cast(base, ti.f32)
    w = ti.Matrix.rows([0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2])
    return base, fx, w  # w[i, d]: weight of node base + i along axis d


@ti.func
def gather(grid_v: ti.template(), b, base, fx, w, inv_dx):
    """Grid to particle: the particle's velocity and its APIC affine velocity C = 4/dx sum_n w_n v_n
    (offset_n - fx)^T, accumulated as sum w v offset^T - v fx^T."""
    new_v = ti.Vector.zero(ti.f32, 3)
    new_C = ti.Matrix.zero(ti.f32, 3, 3)
    for i, j, k in ti.static(ti.ndrange(3, 3, 3)):
        wv = w[i, 0] * w[j, 1] * w[k, 2] * grid_v[b, base[0] + i, base[1] + j, base[2] + k]
        new_v += wv
        new_C += ti.Matrix.cols([wv * i, wv * j, wv * k])
    return new_v, 4.0 * inv_dx * (new_C - new_v.outer_product(fx))

