"""Physics of the batched MPM simulator that a user depends on, each with numbers (quick profile, CPU).

One simulator (B=2: two materials side by side) is compiled once for the module and reset per test.
"""
import numpy as np
import pytest
import taichi as ti

from dcubed_ros.hand import fingertip_positions
from dcubed_ros.hand.collision import FINGER_RADIUS
from dcubed_ros.sim import HandPlacement, Scene, Simulator, shapes
from dcubed_ros.sim.hand_rig import HandRig
from dcubed_ros.sim.sdf import min_sdf

PALM_DOWN = np.array([[0, 1, 0], [0, 0, 1], [1, 0, 0]], float)  # palm -z -> world -y, fingers +x -> world +z
FLOOR = 3 / 48  # quick profile: bound 3 cells of a 48 grid
SLAB_TOP = FLOOR + 0.06
SCALE = 2.0
PLASTIC, ELASTIC = 250.0, 1e7


def pointing_finger_scene():
    """A dough slab and a right hand whose index finger points straight down, 5 mm above the slab centre."""
    slab = shapes.box(3000, (0.5, FLOOR + 0.03, 0.5), (0.24, 0.06, 0.24), seed=1)
    q0 = np.zeros(16)
    q0[1] = np.pi / 2  # index MCP forward: the finger points out of the palm, i.e. down
    tip = PALM_DOWN @ (SCALE * fingertip_positions(q0)[0])  # centre of the fingertip's rounded end
    base = np.array([0.5, SLAB_TOP + 0.005 + SCALE * FINGER_RADIUS, 0.5]) - tip
    return Scene(particles=slab, hands=[HandPlacement("right", tuple(base), PALM_DOWN, q0)], hand_scale=SCALE,
                 youngs_modulus=4000.0, poisson_ratio=0.2, yield_stress=PLASTIC, name="pointing-finger")


@pytest.fixture(scope="module")
def sim():
    s = Simulator(pointing_finger_scene(), n_envs=2, profile="quick", arch="cpu")
    yield s
    s.close()


@pytest.fixture
def fresh(sim):
    sim.reset()
    sim.mpm.set_material(4000.0, 0.2, PLASTIC)
    return sim


def press_actions(sim, down=5, up=5, rest=20):
    a = np.zeros((sim.B, down + up + rest, sim.action_dim))
    a[:, :down, 17] = -1.0  # base translation y: down at full speed (0.01 per env step)
    a[:, down:down + up, 17] = 1.0
    return a


def column_top(x, radius=0.012, centre=(0.5, 0.5)):
    """Height of the dough surface in a thin vertical column (95th percentile of particle heights)."""
    m = np.hypot(x[:, 0] - centre[0], x[:, 2] - centre[1]) < radius
    return np.percentile(x[m, 1], 95)


def test_mass_is_conserved_on_the_grid(fresh):
    sim = fresh
    sim.rollout(press_actions(sim, 3, 0, 0))
    # after a substep's p2g the grid holds exactly the particles' mass (B-spline weights sum to one)
    sim.mpm.clear_grid()
    sim.mpm.p2g()
    grid_mass = sim.mpm.grid_m.to_numpy().reshape(sim.B, -1).sum(1)
    np.testing.assert_allclose(grid_mass, sim.N * sim.mpm.p_mass, rtol=1e-4)
    x = sim.particles()
    assert np.all(np.isfinite(x))
    lo, hi = sim.mpm.bound * sim.mpm.dx, 1 - sim.mpm.bound * sim.mpm.dx
    assert x.min() >= lo - 1e-6 and x.max() <= hi + 1e-6


def test_substeps_are_sized_by_the_material_and_keep_the_env_step():
    """Quick profile: the fewest substeps per 2 ms env step with the dough's elastic wave crossing at most half a
    cell per substep; the paper profile keeps DexDeform's fixed dt."""
    from dcubed_ros import config
    from dcubed_ros.sim.material import lame_parameters
    from dcubed_ros.sim.simulator import substeps_and_dt

    quick = config.profile("quick")["sim"]
    counts = {}
    for E in (4000.0, 40000.0):
        scene = Scene(particles=np.zeros((1, 3)), youngs_modulus=E, poisson_ratio=0.2)
        S, dt = substeps_and_dt(quick, scene)
        mu, lam = lame_parameters(E, 0.2)
        courant = lambda step: np.sqrt(lam + 2 * mu) * step * quick["n_grid"]  # noqa: E731
        assert S * dt == pytest.approx(2e-3)
        assert courant(dt) <= 0.5 < courant(2e-3 / (S - 1))  # within the bound, and one substep fewer is not
        counts[E] = S
    assert counts == {4000.0: 13, 40000.0: 41}
    assert substeps_and_dt(config.profile("paper")["sim"], scene) == (40, 5e-5)


def test_resting_slab_settles_and_stays_put(fresh):
    sim = fresh
    state = sim.get_state()
    state["hand_base_t"] = state["hand_base_t"] + np.array([0.0, 0.4, 0.0])  # hand well out of the way
    sim.set_state(state)
    x0 = sim.particles()[0]
    idle = np.zeros((sim.B, 20, sim.action_dim))
    sim.rollout(idle)  # settle (the sampled slab relaxes a little onto the floor)
    settled = sim.particles()[0]
    for _ in range(5):  # 100 more env steps (1300 substeps)
        sim.rollout(idle)
    x = sim.particles()[0]
    v = sim.mpm.v.to_numpy()[0]
    assert np.abs(settled.mean(0) - x0.mean(0)).max() < 0.005, "settling moved the slab"
    assert np.abs(x.mean(0) - settled.mean(0)).max() < 5e-4, "a resting slab drifts"
    assert np.abs(x - settled).max() < 5e-3, "particles wander in a resting slab"
    assert np.linalg.norm(v, axis=1).max() < 0.02, "a resting slab keeps moving"
    assert x[:, 1].max() < x0[:, 1].max() + 1e-3 and x[:, 1].min() >= FLOOR - 1e-6


def test_finger_leaves_a_dent_in_dough_but_not_in_an_elastic_block(fresh):
    sim = fresh
    sim.mpm.set_material(4000.0, 0.2, [PLASTIC, ELASTIC])  # env 0 dough, env 1 rubber-like
    x = sim.rollout(press_actions(sim))  # 4.5 cm deep into a 6 cm slab, out again, then rest
    surface = [column_top(x[b], centre=(0.5, 0.6)) for b in range(2)]  # away from the finger
    dent = [surface[b] - column_top(x[b]) for b in range(2)]
    assert dent[0] > 0.01, f"plastic dough should keep a dent (got {dent[0]:.4f})"
    assert dent[1] < 0.35 * dent[0], f"elastic material should spring back (dent {dent[1]:.4f} vs {dent[0]:.4f})"
    # the dent stays: 20 more resting steps change it by less than a millimetre
    x2 = sim.rollout(np.zeros((sim.B, 20, sim.action_dim)))
    assert abs((column_top(x2[0], centre=(0.5, 0.6)) - column_top(x2[0])) - dent[0]) < 1e-3


def test_particles_do_not_tunnel_through_a_moving_finger(fresh):
    sim = fresh
    inside = []

    def count(step, s):
        R, t = s.primitive_poses()
        x = s.particles()
        inside.append(max((min_sdf(x[b], R[b], t[b], s.hands.prim_kind, s.hands.prim_size) < 0).mean()
                          for b in range(s.B)))

    sim.rollout(press_actions(sim, 5, 5, 0), callback=count)
    assert max(inside) < 0.01, f"up to {max(inside):.2%} of the particles inside the hand"


def test_batched_environment_equals_the_same_environment_alone(fresh):
    sim = fresh
    rng = np.random.default_rng(3)
    a = rng.uniform(-1, 1, size=(2, 8, sim.action_dim))
    a[:, :, 17] = -0.8  # make sure the finger reaches the dough
    batched = sim.rollout(a)
    assert np.abs(batched[0] - batched[1]).max() > 1e-3, "the two environments should differ"
    for B in (1, 3):  # 3: not a power of two (Taichi's sparse grid once corrupted such batches)
        other = Simulator(sim.scene, n_envs=B, profile="quick", arch="cpu")
        try:
            x = other.rollout(np.concatenate([a[1:2], a[:1], a[1:2]])[:B])
        finally:
            other.close()
        np.testing.assert_allclose(x[0], batched[1], atol=1e-6)
        if B == 3:
            np.testing.assert_allclose(x[1], batched[0], atol=1e-6)
            np.testing.assert_allclose(x[2], batched[1], atol=1e-6)


def test_saved_state_branches_exactly(fresh):
    sim = fresh
    a = press_actions(sim, 4, 2, 0)
    sim.rollout(a[:, :3])
    state = sim.get_state()
    first = sim.rollout(a[:, 3:])
    sim.set_state(state)
    np.testing.assert_array_equal(sim.rollout(a[:, 3:]), first)
    # a one-environment state fills every environment
    sim.set_state(Simulator.select(state, 0))
    x = sim.particles()
    np.testing.assert_array_equal(x[0], x[1])


def test_fewer_candidates_than_environments_step_only_those(fresh):
    """A planner scores its predicted mean and its chosen plan in its batch simulator's first environment: the
    same motion as in a full batch, the other environments left where they were."""
    sim = fresh
    a = press_actions(sim, 4, 2, 2)
    a[1, :, 1] = 1.0  # env 1 also bends the index finger: a different motion
    state = sim.get_state()
    both = sim.rollout(a)
    sim.set_state(state)
    one = sim.rollout(a[:1])
    assert one.shape == (1, sim.N, 3) and np.abs(one[0] - state["x"][0]).max() > 1e-3  # the slab was pressed
    np.testing.assert_allclose(one[0], both[0], atol=1e-6)
    np.testing.assert_array_equal(sim.particles()[1], state["x"][1])  # env 1 was not stepped
    np.testing.assert_array_equal(sim.get_state()["hand_q"][1], state["hand_q"][1])  # nor was its hand
    sim.set_state(state)
    np.testing.assert_allclose(sim.rollout(a), both, atol=1e-6)  # and the whole batch steps again


def test_actions_are_clipped_and_bad_actions_refused_before_any_kernel(fresh):
    sim = fresh
    a = press_actions(sim, 3, 0, 0)[:1]
    big = np.concatenate([a, 5.0 * a])  # env 1 asks for 5x the speed: clipped to the same motion
    x = sim.rollout(big)
    np.testing.assert_array_equal(x[0], x[1])
    before, steps = sim.get_state(), sim.steps_taken
    bad = np.zeros((2, 2, sim.action_dim))
    bad[1, 1, 3] = np.nan
    with pytest.raises(ValueError, match=r"non-finite action \(env 1, step 1, dim 3\)"):
        sim.rollout(bad)
    bad[1, 1, 3] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        sim.step(bad[:, 1])
    with pytest.raises(ValueError, match=r"\(n <= B=2, T, 22\)"):
        sim.rollout(np.zeros((2, 2, 16)))
    with pytest.raises(ValueError, match="B=2"):
        sim.rollout(np.zeros((3, 2, 22)))
    assert sim.steps_taken == steps
    np.testing.assert_array_equal(sim.get_state()["x"], before["x"])


def test_hand_rig_action_layout_fixed_base_and_two_hands():
    right, left = HandPlacement("right", (0.3, 0.3, 0.5)), HandPlacement("left", (0.7, 0.3, 0.5))
    dual = HandRig(3, [right, left], 2.0, False, 10, 0.0264, 0.01, 0.015)
    assert dual.action_dim == 44 and dual.n_primitives == 2 * 13
    fixed = HandRig(3, [right], 2.0, True, 10, 0.0264, 0.01, 0.015)
    assert fixed.action_dim == 16
    t0 = fixed.base_t.copy()
    fixed.step(np.ones((3, 16)))
    np.testing.assert_array_equal(fixed.base_t, t0)  # the base never moves
    np.testing.assert_allclose(fixed.q[0, 0, 0], 0.0264)
    for _ in range(200):  # joints saturate at their limits
        fixed.step(np.ones((3, 16)))
    np.testing.assert_allclose(fixed.q[0, 0], fixed.q.max(axis=(0, 1)))
    from dcubed_ros.hand import UPPER
    np.testing.assert_allclose(fixed.q[0, 0], UPPER)
    # a mirrored left hand: its primitives mirror the right hand's about the base
    R, t = dual.current_poses()
    rel_r, rel_l = t[0, :13] - right.position, t[0, 13:] - left.position
    np.testing.assert_allclose(rel_l, rel_r * np.array([1, -1, 1]), atol=1e-12)


def test_hand_rig_steps_the_first_n_environments_alone():
    """The batch simulator steps a few of its environments for most rollouts: the rig moves those hands as a
    whole batch would and leaves the others where they are."""
    right, left = HandPlacement("right", (0.3, 0.3, 0.5)), HandPlacement("left", (0.7, 0.3, 0.5))
    full, part = (HandRig(3, [right, left], 2.0, False, 10, 0.0264, 0.01, 0.015) for _ in range(2))
    a = np.random.default_rng(0).uniform(-1, 1, (3, full.action_dim))
    R_full, t_full = full.step(a)
    before = part.get_state()
    R, t = part.step(a[:1])
    assert R.shape == (11, 1, 26, 3, 3) and t.shape == (11, 1, 26, 3)
    np.testing.assert_allclose(R[:, 0], R_full[:, 0], atol=1e-12)
    np.testing.assert_allclose(t[:, 0], t_full[:, 0], atol=1e-12)
    after = part.get_state()
    for k in before:
        np.testing.assert_allclose(after[k][0], full.get_state()[k][0], atol=1e-12)
        np.testing.assert_array_equal(after[k][1:], before[k][1:])
    with pytest.raises(ValueError, match="1 to 3 environments, got actions for 4"):
        part.step(np.zeros((4, full.action_dim)))


def test_jacobi_svd_matches_numpy(sim):
    from dcubed_ros.sim.svd3 import svd3

    rng = np.random.default_rng(0)
    n = 512
    Fs = [np.eye(3) + 1e-4 * rng.normal(size=(n, 3, 3)),  # dough at rest: nearly equal singular values
          np.eye(3) + 0.3 * rng.normal(size=(n, 3, 3)),  # large deformations
          np.diag([1.2, 1.2, 0.7]) + 1e-6 * rng.normal(size=(n, 3, 3))]  # exactly repeated singular values
    F = np.concatenate(Fs).astype(np.float32)
    F = F[np.linalg.det(F) > 0.05]
    src = ti.Matrix.field(3, 3, ti.f32, len(F))
    rot = ti.Matrix.field(3, 3, ti.f32, len(F))
    sig = ti.Vector.field(3, ti.f32, len(F))
    src.from_numpy(F)

    @ti.kernel
    def run():
        for i in src:
            U, s, V = svd3(src[i], ti.Matrix.identity(ti.f32, 3))
            rot[i] = U @ V.transpose()
            sig[i] = s

    run()
    U, s, Vt = np.linalg.svd(F.astype(np.float64))
    np.testing.assert_allclose(rot.to_numpy(), U @ Vt, atol=2e-4)
    np.testing.assert_allclose(np.sort(sig.to_numpy(), 1), np.sort(s, 1), rtol=2e-5)


def test_the_hands_grip_is_a_rate_not_a_per_substep_factor(sim):
    """A node approaching a resting box inside its soft layer keeps (1 - influence) of its velocity per
    reference substep: two substeps of half the length (blend_power 0.5) leave what one full one does, so the
    substep count does not change how hard the hand holds the dough."""
    from dcubed_ros.sim.contact import primitive_contact

    softness, depth = 666.0, 0.002  # influence exp(-666 * 0.002) = 0.26
    out = ti.Vector.field(3, ti.f32, 3)

    @ti.kernel
    def run():
        R, t, size = ti.Matrix.identity(ti.f32, 3), ti.Vector([0.0, 0.0, 0.0]), ti.Vector([0.1, 0.1, 0.1])
        xg = ti.Vector([0.0, 0.1 + depth, 0.0])  # above the box's top face
        v = ti.Vector([0.0, -1.0, 0.0])  # straight down into it
        out[0] = primitive_contact(v, xg, R, t, R, t, 1, size, 0.0, softness, 0.0, 1e-4, 1.0)
        half = primitive_contact(v, xg, R, t, R, t, 1, size, 0.0, softness, 0.0, 5e-5, 0.5)
        out[1] = primitive_contact(half, xg, R, t, R, t, 1, size, 0.0, softness, 0.0, 5e-5, 0.5)
        out[2] = half

    run()
    one, two, half = out.to_numpy()
    keep = 1.0 - np.exp(-softness * depth)
    assert one[1] == pytest.approx(-keep, rel=1e-5)
    assert two[1] == pytest.approx(one[1], rel=1e-5) and half[1] == pytest.approx(-np.sqrt(keep), rel=1e-5)
