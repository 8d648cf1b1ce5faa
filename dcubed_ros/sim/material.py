"""The dough's constitutive model, shared by both MPM programs: fixed-corotated elasticity and von Mises
plasticity on the Hencky (logarithmic) strain, as PlasticineLab and DexDeform.

`von_mises` is the return mapping on the singular values of the trial deformation; `von_mises_jacobian`
is its derivative, which the differentiable simulator needs for its hand-written SVD backward pass.
"""
import numpy as np
import taichi as ti


def lame_parameters(youngs_modulus, poisson_ratio):
    """(mu, lambda) from Young's modulus and Poisson's ratio (arrays broadcast)."""
    E, nu = np.asarray(youngs_modulus, np.float64), np.asarray(poisson_ratio, np.float64)
    return E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))


@ti.func
def corotated_stress(F, R, J, mu, lam, scale):
    """Fixed-corotated Kirchhoff stress of deformation F (rotation R, volume ratio J), times `scale`
    (-dt * volume * 4 / dx^2, the MLS-MPM factor)."""
    stress = 2.0 * mu * (F - R) @ F.transpose() + ti.Matrix.identity(ti.f32, 3) * lam * J * (J - 1.0)
    return scale * stress


@ti.func
def von_mises(sig, mu, yield_stress, min_sigma):
    """Singular values after the return mapping, and whether F must be rebuilt from them (plastic flow or a
    singular value clamped from below); otherwise F stays as it is."""
    eps = ti.log(ti.max(sig, min_sigma))
    eps_hat = eps - eps.sum() / 3.0
    eps_hat_norm = eps_hat.norm(1e-12)
    dgamma = eps_hat_norm - yield_stress / (2.0 * mu)
    sig_new = ti.max(sig, min_sigma)
    project = dgamma > 0 or sig.min() < min_sigma
    if project:
        if dgamma > 0:
            eps -= dgamma / eps_hat_norm * eps_hat
        sig_new = ti.exp(eps)
    return sig_new, project


@ti.func
def von_mises_jacobian(sig, sig_new, mu, yield_stress, min_sigma):
    """d sig_new / d sig (3x3) of `von_mises`. On the yield surface eps_new = mean(eps) + r n with
    r = yield / (2 mu) and n = eps_hat / |eps_hat|, so d eps_new / d eps = 11^T/3 + r/|eps_hat| (I - 11^T/3 - nn^T)."""
    sc = ti.max(sig, min_sigma)
    eps = ti.log(sc)
    eps_hat = eps - eps.sum() / 3.0
    eps_hat_norm = eps_hat.norm(1e-12)
    r = yield_stress / (2.0 * mu)
    D = ti.Matrix.identity(ti.f32, 3)
    if eps_hat_norm - r > 0:
        n = eps_hat / eps_hat_norm
        third = ti.Matrix([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]) / 3.0
        D = third + (r / eps_hat_norm) * (ti.Matrix.identity(ti.f32, 3) - third - n.outer_product(n))
    jac = ti.Matrix.zero(ti.f32, 3, 3)
    for i, k in ti.static(ti.ndrange(3, 3)):
        if sig[k] >= min_sigma:  # a clamped singular value does not move sig_new
            jac[i, k] = sig_new[i] * D[i, k] / sc[k]
    return jac
