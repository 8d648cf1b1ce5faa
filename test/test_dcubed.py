"""D-Cubed (Algorithm 1) on a real task with the shipped quick skills: a small budget, checked for what the
planner relies on (valid actions, monotone best cost, exact budget accounting, cancellation)."""
import numpy as np
import pytest

from dcubed_ros.optim.dcubed import DCubed, DCubedConfig, strided_schedule
from dcubed_ros.optim.problem import Problem
from dcubed_ros.skills.pretrained import load_skills


@pytest.fixture(scope="module")
def setup():
    skills = load_skills("quick")
    prob, mean_prob = Problem("flip", 2, "quick", n_envs=2, arch="cpu"), Problem("flip", 2, "quick", 1, arch="cpu")
    yield skills, prob, mean_prob
    prob.close()
    mean_prob.close()


def test_strided_schedule_matches_the_full_posterior_when_not_strided():
    skills = load_skills("quick")
    ldm = skills.ldm
    taus, coefs = strided_schedule(ldm.alphas_cumprod, ldm.n_steps)
    assert taus == list(range(ldm.n_steps - 1, -1, -1))
    for t, (c0, ct, var) in zip(taus[:5] + taus[-5:], coefs[:5] + coefs[-5:]):
        assert c0 == pytest.approx(ldm.coef_x0[t].item(), rel=1e-4, abs=1e-7)
        assert ct == pytest.approx(ldm.coef_xt[t].item(), rel=1e-4, abs=1e-7)
        assert var == pytest.approx(ldm.posterior_variance[t].item(), rel=1e-4, abs=1e-9)
    taus, coefs = strided_schedule(ldm.alphas_cumprod, 4)
    assert taus[0] == ldm.n_steps - 1 and taus[-1] == 0 and len(taus) == 4
    assert coefs[-1][2] == pytest.approx(0.0, abs=1e-9)  # the last step is deterministic


def test_dcubed_returns_the_best_trajectory_it_evaluated(setup):
    skills, prob, mean_prob = setup
    seen = []
    res = DCubed(skills, prob, mean_prob, DCubedConfig(samples=2, reverse_steps=2, seed=1)).run(progress=seen.append)
    assert res.actions.shape == (150, 16) and np.abs(res.actions).max() <= 1.0  # flip: fixed base, 16 joints
    assert res.evaluations == 2 * (2 + 1) == seen[-1].evaluations
    best = [r.best_cost for r in seen]
    assert all(b1 <= b0 for b0, b1 in zip(best, best[1:])) and res.cost == best[-1]
    # the returned actions reproduce their recorded cost (the CPU simulator is deterministic) and no step's
    # candidates or mean did better
    assert mean_prob.evaluate(res.actions[None])[0] == pytest.approx(res.cost, rel=1e-6)
    assert res.cost <= min(min(r.batch_best, r.current_cost) for r in seen)


def test_paper_return_value_is_the_best_mean(setup):
    skills, prob, mean_prob = setup
    seen = []
    cfg = DCubedConfig(samples=2, reverse_steps=2, seed=1, return_best_evaluated=False)
    res = DCubed(skills, prob, mean_prob, cfg).run(progress=seen.append)
    assert res.cost == min(r.current_cost for r in seen)  # C_best: the predicted means' costs only
    assert mean_prob.evaluate(res.actions[None])[0] == pytest.approx(res.cost, rel=1e-6)


def test_cancel_stops_after_the_current_step(setup):
    skills, prob, mean_prob = setup
    res = DCubed(skills, prob, mean_prob, DCubedConfig(samples=2, reverse_steps=5)).run(should_stop=lambda: True)
    assert res.cancelled and len(res.history) == 1 and res.evaluations == 3
    assert np.all(np.isfinite(res.actions))


def test_wrong_batch_is_refused(setup):
    skills, prob, mean_prob = setup
    with pytest.raises(ValueError, match="candidates"):
        DCubed(skills, prob, mean_prob, DCubedConfig(samples=4))
