"""The six benchmark tasks, their shipped goals, the Sinkhorn cost and the normalised improvement."""
import numpy as np
import pytest
import torch
from geomloss import SamplesLoss

from dcubed_ros import config
from dcubed_ros.optim.cost import ShapeCost, check_cloud, normalised_improvement, sinkhorn
from dcubed_ros.sim import goals
from dcubed_ros.sim.tasks import TASKS, build_scene, get_task, make_simulator

PROFILE = "quick"
N = config.profile(PROFILE)["sim"]["particles"]
EXPECTED_PARTICLES = {"folding": N, "wrap": N + N // 3, "flip": N, "bun": N, "rope": 2 * N, "dumpling": N}


@pytest.mark.parametrize("name", list(TASKS))
def test_task_scene_has_stated_particles_inside_the_domain(name):
    spec = get_task(name)
    scene = build_scene(spec, PROFILE)
    assert scene.particles.shape == (EXPECTED_PARTICLES[name], 3)
    floor = config.profile(PROFILE)["sim"]["bound"] / config.profile(PROFILE)["sim"]["n_grid"]
    lo, hi = scene.particles.min(0), scene.particles.max(0)
    assert lo[1] >= floor - 1e-6 and np.all(lo > 0) and np.all(hi < 1), (lo, hi)
    assert len(scene.hands) == spec.n_hands and scene.fixed_base == spec.fixed_base
    assert len(spec.demos) == goals.GOALS_PER_TASK


@pytest.mark.parametrize("name", list(TASKS))
def test_shipped_goals_are_physical_and_distinct(name):
    data = goals.load(name, PROFILE)
    g = data["goals"]
    assert g.shape == (goals.GOALS_PER_TASK, EXPECTED_PARTICLES[name], 3) and np.all(np.isfinite(g))
    assert data["actions"].shape == (goals.GOALS_PER_TASK, get_task(name).horizon,
                                     get_task(name).n_hands * (16 if get_task(name).fixed_base else 22))
    assert np.abs(data["actions"]).max() <= 1.0
    d0 = np.array(data["meta"]["d0"])
    assert np.all(d0 > 0.01), f"every goal differs from the start (d0 = {d0})"
    start = build_scene(get_task(name), PROFILE).particles
    moved = [np.abs(gi - start).max() for gi in g]
    assert min(moved) > 0.02


def test_goal_generation_is_deterministic_and_demo_replay_reaches_its_goal():
    # the flip task is the fastest to simulate; regenerate its goals and compare with the shipped file
    shipped = goals.load("flip", PROFILE)
    fresh = goals.generate("flip", PROFILE, arch="cpu")
    np.testing.assert_allclose(fresh["goals"], shipped["goals"], atol=2e-3)  # float16 storage
    cost = ShapeCost(shipped["goals"][2], len(fresh["goals"][2]), PROFILE)
    d0, dT = shipped["meta"]["d0"][2], cost.metric(fresh["goals"][2])
    assert normalised_improvement(d0, dT) >= 0.9
    # doing nothing scores (about) zero
    sim = make_simulator("flip", PROFILE, n_envs=1, arch="cpu")
    idle = sim.rollout(np.zeros((1, get_task("flip").horizon, sim.action_dim)))
    sim.close()
    assert normalised_improvement(d0, cost.metric(idle[0])) < 0.1


def test_sinkhorn_cost_agrees_with_geomloss_and_is_a_divergence():
    rng = np.random.default_rng(0)
    x, y = rng.random((300, 3)).astype(np.float32), (0.3 * rng.random((300, 3)) + 0.2).astype(np.float32)
    direct = SamplesLoss("sinkhorn", p=1, blur=1e-4)(torch.tensor(x), torch.tensor(y)).item()
    ours = sinkhorn(x[None], y, 1e-4)[0]
    assert ours == pytest.approx(direct, rel=1e-4)
    assert sinkhorn(y[None], x, 1e-4)[0] == pytest.approx(ours, rel=1e-3)  # symmetric
    assert abs(sinkhorn(x[None], x, 1e-4)[0]) < 1e-4  # zero for identical clouds
    batch = sinkhorn(np.stack([x, y]), y, 1e-4)  # batched: one row per candidate
    assert batch[0] == pytest.approx(ours, rel=1e-4) and abs(batch[1]) < 1e-4
    cost = ShapeCost(y, len(x), PROFILE)
    assert cost.in_loop(np.stack([x, y]))[0] > cost.in_loop(np.stack([x, y]))[1]


@pytest.mark.parametrize("bad, message", [
    (np.full((10, 3), np.nan), "NaN"), (np.zeros((10, 2)), r"\(N, 3\)"), (np.zeros((0, 3)), "empty"),
    (np.zeros((2, 5, 3)), r"\(N, 3\)")])
def test_malformed_goals_are_refused(bad, message):
    with pytest.raises(ValueError, match=message):
        check_cloud(bad)
    with pytest.raises(ValueError, match=message):
        ShapeCost(bad, 100)


def test_unknown_task_and_goal_index_are_clear_errors():
    with pytest.raises(ValueError, match="unknown task 'fold'.*folding"):
        get_task("fold")
    with pytest.raises(IndexError, match="0..4"):
        goals.load_goal("folding", 7)


def test_a_single_hand_task_can_be_planned_with_its_base_fixed():
    """base "fixed": a free-base single-hand task in the fixed-base action space (16 joint actions, the
    wrist held where the task puts it), whose joint trajectory names exactly the LEAP hand's joints; a
    two-hand task is refused (there is no one wrist to hold)."""
    from dcubed_ros.hand import JOINT_NAMES
    from dcubed_ros.optim.planning import actions_from_trajectory, joint_trajectory, wrist_paths

    assert get_task("folding", "fixed").fixed_base and not get_task("folding").fixed_base
    sim = make_simulator("folding", "quick", n_envs=1, arch="cpu", base="fixed")
    try:
        assert sim.action_dim == 16
        before = sim.get_state()["hand_base_t"].copy()
        sim.rollout(np.ones((1, 5, 16)))
        np.testing.assert_array_equal(sim.get_state()["hand_base_t"], before)
    finally:
        sim.close()
    actions = np.random.default_rng(0).uniform(-1, 1, (150, 16))
    names, positions = joint_trajectory("folding", "quick", actions, "fixed")
    assert names == list(JOINT_NAMES) and positions.shape == (151, 16) and wrist_paths(names, positions) == {}
    np.testing.assert_allclose(actions_from_trajectory("folding", "quick", names, positions), actions, atol=1e-9)
    free_names, free = joint_trajectory("folding", "quick", np.zeros((3, 22)))
    assert list(wrist_paths(free_names, free)) == ["wrist"]
    with pytest.raises(ValueError, match="2 hands"):
        get_task("rope", "fixed")
    with pytest.raises(ValueError, match="unknown base"):
        get_task("folding", "tilted")
