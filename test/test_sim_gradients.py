"""The differentiable simulator: the same physics as the batched simulator, gradients that match finite
differences (through the MPM, the hand-written SVD backward and the hand kinematics), and clear errors."""
import numpy as np
import pytest
import torch

from dcubed_ros.sim.diff_mpm import DiffMPM
from dcubed_ros.sim.differentiable import make_differentiable_simulator
from dcubed_ros.sim.tasks import TASKS, get_task, make_simulator


@pytest.fixture(scope="module")
def folding():
    dsim = make_differentiable_simulator("folding", "quick", n_envs=1, arch="cpu")
    yield dsim
    dsim.close()


def random_actions(dim, steps, seed):
    return np.random.default_rng(seed).uniform(-1, 1, (1, steps, dim))


@pytest.mark.parametrize("task", ["folding", next(t for t in TASKS if get_task(t).n_hands == 2)])
def test_torch_hand_poses_equal_the_rigs(task):
    from dcubed_ros.sim.differentiable import DifferentiableSimulator
    from dcubed_ros.sim.tasks import build_scene

    spec = get_task(task)
    sim = make_simulator(task, "quick", n_envs=1, arch="cpu")
    dsim = DifferentiableSimulator.__new__(DifferentiableSimulator)  # the torch half only: no Taichi program
    dsim.hands, dsim.S = sim.hands, sim.substeps
    a = random_actions(sim.action_dim, 5, seed=1) * 1.5  # some beyond [-1, 1]: clipped as the simulator does
    R, t = dsim.primitive_poses(torch.tensor(a))
    sim.hands.reset()
    for k in range(a.shape[1]):
        R_ref, t_ref = sim.hands.step(np.clip(a[:, k], -1, 1))
        np.testing.assert_allclose(R[k].numpy(), R_ref, atol=1e-9)
        np.testing.assert_allclose(t[k].numpy(), t_ref, atol=1e-9)
    sim.close()
    assert build_scene(spec, "quick").hands  # (the task has hands to move)


def test_forward_pass_equals_the_batched_simulator(folding):
    a = random_actions(folding.action_dim, 4, seed=0)
    sim = make_simulator("folding", "quick", n_envs=1, arch="cpu")
    ref = sim.rollout(a)
    sim.close()
    x = folding.final_particles(torch.tensor(a)).numpy()
    assert np.abs(ref - folding.rest["x"]).max() > 0.01  # the hand moved the dough
    assert np.abs(x - ref).max() < 1e-5


def test_the_one_kernel_grid_update_equals_the_staged_kernels_that_are_differentiated(folding):
    # the passes run grid_update; the gradients are those of grid_op's kernels: both must be one function,
    # down to every contact stage the gradient kernels read
    folding.final_particles(torch.tensor(random_actions(folding.action_dim, 4, seed=0)))
    m, s = folding.mpm, folding.mpm.S - 1

    def grid(run):
        m.clear_grid(*m.env_box)
        m.p2g(s)
        run()
        return m.grid_v_out.to_numpy(), m.grid_v_stage.to_numpy()

    out_ref, stages_ref = grid(lambda: m.grid_op(s))
    out, stages = grid(lambda: m.grid_update(s, *m.env_box))
    m.prim_reach.fill(-1.0)  # no node within reach: the same substep without contact
    out_free, _ = grid(lambda: m.grid_op(s))
    m.prim_reach.from_numpy(m.prim_reach_host)
    assert np.abs(out_ref - out_free).max() > 0.1  # the hand is in contact with the dough
    # not to the bit: a primitive's velocity at a node, (R1 q + t1 - xg) / dt, cancels a substep's motion
    # (~1e-5) against positions (~0.5) in float32, so a kernel compiled another way moves it by ~1e-3
    np.testing.assert_allclose(stages, stages_ref, rtol=0, atol=2e-3)
    np.testing.assert_allclose(out, out_ref, rtol=0, atol=2e-3)


def test_forward_pass_stays_exact_when_particles_leave_the_active_block(folding):
    # a block smaller than the particles' start box: every env step must notice and run again over the
    # particles' whole history, and the result must not change
    a = random_actions(folding.action_dim, 2, seed=3)
    x_ref = folding.final_particles(torch.tensor(a)).numpy()
    folding.mpm.box_pad, reruns = -2, folding.mpm.reruns
    try:
        x = folding.final_particles(torch.tensor(a)).numpy()
    finally:
        folding.mpm.box_pad = 2
    assert folding.mpm.reruns - reruns >= 2
    np.testing.assert_array_equal(x, x_ref)


def test_action_gradient_matches_finite_differences(folding):
    rng = np.random.default_rng(2)
    a = random_actions(folding.action_dim, 3, seed=2)
    w = torch.tensor(rng.normal(size=(1, folding.N, 3)))

    def loss(actions):
        return (folding.final_particles(actions) * w).sum()

    at = torch.tensor(a, requires_grad=True)
    loss(at).backward()
    g = at.grad.numpy()
    assert np.all(np.isfinite(g)) and np.abs(g).max() > 0
    eps = 1e-2
    for _ in range(2):
        d = rng.normal(size=a.shape)
        d /= np.linalg.norm(d)
        with torch.no_grad():
            fd = (float(loss(torch.tensor(a + eps * d))) - float(loss(torch.tensor(a - eps * d)))) / (2 * eps)
        assert float((g * d).sum()) == pytest.approx(fd, rel=0.1, abs=1e-3)


def rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_svd_backward_matches_finite_differences_elastic_plastic_and_repeated_singular_values():
    """deform_grad (hand-written) against finite differences of deform, in the regimes that matter: elastic,
    plastic flow, a clamped singular value, and repeated singular values (dough at rest, equal stretches)."""
    rng = np.random.default_rng(0)
    cases = [np.eye(3), rotation(rng),  # at rest: all singular values equal
             rotation(rng) @ np.diag([1.02, 0.99, 1.0]) @ rotation(rng),  # elastic
             rotation(rng) @ np.diag([1.3, 0.85, 0.95]) @ rotation(rng),  # plastic flow
             rotation(rng) @ np.diag([1.25, 1.25, 0.7]) @ rotation(rng),  # plastic, two equal singular values
             rotation(rng) @ np.diag([1.1, 1.0, 0.03]) @ rotation(rng)]  # a singular value below the clamp
    n = len(cases)
    mpm = DiffMPM(1, n, 8, 0, 1, 1e-4)
    mpm.set_material(4000.0, 0.2, 150.0)
    mpm.load(mpm.rest_state(np.full((n, 3), 0.5)))
    WF, WR, wJ = rng.normal(size=(1, n, 3, 3)), rng.normal(size=(1, n, 3, 3)), rng.normal(size=(1, n))

    def run(F):
        mpm.F_trial.from_numpy(F.astype(np.float32)[None])
        mpm.deform(0)
        F1, R1, J1 = mpm.F.to_numpy()[1], mpm.R.to_numpy()[1], mpm.J.to_numpy()[1]
        return (WF * F1).sum(axis=(-2, -1)) + (WR * R1).sum(axis=(-2, -1)) + wJ * J1  # (1, n)

    F0 = np.stack(cases)[None]
    run(F0)
    mpm.zero_grads()
    mpm.set_end_grads({"F": WF, "R": WR, "J": wJ})
    mpm.deform_grad(0)
    g = mpm.F_trial.grad.to_numpy()[0]
    eps = 1e-3
    fd = np.zeros_like(F0)
    for i in range(3):
        for j in range(3):
            dF = np.zeros_like(F0)
            dF[..., i, j] = eps
            fd[..., i, j] = (run(F0 + dF) - run(F0 - dF)) / (2 * eps)
    for c in range(n):
        err = np.linalg.norm(g[0, c] - fd[0, c]) / max(np.linalg.norm(fd[0, c]), 1e-3)
        assert err < 0.03, f"case {c}: relative error {err:.3g}\nad {g[0, c]}\nfd {fd[0, c]}"


def test_bad_actions_are_refused(folding):
    a = torch.zeros((1, 3, folding.action_dim), dtype=torch.float64)
    a[0, 1, 2] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        folding.final_particles(a)
    with pytest.raises(ValueError, match="shaped"):
        folding.final_particles(torch.zeros((2, 3, folding.action_dim)))
