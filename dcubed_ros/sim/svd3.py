"""A 3x3 singular value decomposition for the MPM kernels: warm-started cyclic Jacobi on F^T F.

Taichi's built-in `ti.svd` (Sifakis et al.) is accurate but was 90% of a CPU substep's stress update.
Plasticity only needs F = U diag(sigma) V^T with orthonormal U, V: Jacobi rotations diagonalise the
symmetric F^T F = V diag(sigma^2) V^T with an exactly orthonormal V (also when singular values coincide,
the common case of dough at rest), and U = F V diag(1/sigma).

A particle's F changes little per substep, so each particle keeps last substep's V: V0^T F^T F V0 is then
nearly diagonal and one sweep usually reaches float32 round-off (quadratic convergence); more sweeps run
only while the off-diagonal part is still large. V is re-orthonormalised every call so round-off cannot
accumulate over thousands of substeps. Accuracy against numpy is tested in test/test_sim_physics.py.
"""
import taichi as ti


@ti.func
def _rotate(A: ti.template(), V: ti.template(), p: ti.template(), q: ti.template()):
    """One Jacobi rotation zeroing A[p, q] of the symmetric A, accumulated into V."""
    apq = A[p, q]
    if ti.abs(apq) > 1e-30:
        tau = (A[q, q] - A[p, p]) / (2.0 * apq)
        t = 1.0
        if tau != 0.0:
            t = ti.math.sign(tau) / (ti.abs(tau) + ti.sqrt(1.0 + tau * tau))
        c = 1.0 / ti.sqrt(1.0 + t * t)
        s = t * c
        for k in ti.static(range(3)):
            akp, akq = A[k, p], A[k, q]
            A[k, p] = c * akp - s * akq
            A[k, q] = s * akp + c * akq
        for k in ti.static(range(3)):
            apk, aqk = A[p, k], A[q, k]
            A[p, k] = c * apk - s * aqk
            A[q, k] = s * apk + c * aqk
        for k in ti.static(range(3)):
            vkp, vkq = V[k, p], V[k, q]
            V[k, p] = c * vkp - s * vkq
            V[k, q] = s * vkp + c * vkq


MAX_SWEEPS = 4
TOLERANCE = 1e-5  # off-diagonal size relative to the diagonal at which Jacobi stops (errors stay first order in it)


@ti.func
def _orthonormalise(V):
    c0 = V[:, 0].normalized()
    c1 = V[:, 1] - c0.dot(V[:, 1]) * c0
    c1 = c1.normalized()
    c2 = c0.cross(c1)
    return ti.Matrix.cols([c0, c1, c2])


@ti.func
def svd3(F, V0):
    """F -> (U, sigma as a 3-vector, V) with F = U diag(sigma) V^T, starting from the guess V0.

    sigma > 0 always (no sign handling: MPM clamps singular values from below, so an inverted element is
    treated like a squashed one).
    """
    V = _orthonormalise(V0)
    A = V.transpose() @ (F.transpose() @ F) @ V
    for _ in range(MAX_SWEEPS):
        _rotate(A, V, 0, 1)
        _rotate(A, V, 0, 2)
        _rotate(A, V, 1, 2)
        off = ti.abs(A[0, 1]) + ti.abs(A[0, 2]) + ti.abs(A[1, 2])
        if off <= TOLERANCE * (ti.abs(A[0, 0]) + ti.abs(A[1, 1]) + ti.abs(A[2, 2])):
            break
    sig = ti.Vector([ti.sqrt(ti.max(A[0, 0], 1e-30)), ti.sqrt(ti.max(A[1, 1], 1e-30)),
                     ti.sqrt(ti.max(A[2, 2], 1e-30))])
    U = F @ V
    for k in ti.static(range(3)):
        for r in ti.static(range(3)):
            U[r, k] /= sig[k]
    return U, sig, V
