"""D-Cubed (Algorithm 1) on a real task with the shipped quick skills: a small budget, checked for what the
planner relies on (valid actions, monotone best cost, exact budget accounting, cancellation)."""
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dcubed_ros.optim.dcubed import IID_STREAM, RESTART_STREAM, SECOND_LDM_STREAM, DCubed, DCubedConfig, evaluation_steps, round_seed, stream_seed, strided_schedule
from dcubed_ros.optim.problem import Problem
from dcubed_ros.skills import checkpoint as ckpt
from dcubed_ros.skills.pretrained import ReframedLDM, load_second_ldm, load_skills, shipped_dir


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
    # one step visits the top step and jumps to clean latents (it used to score pure noise as clean latents)
    taus, coefs = strided_schedule(ldm.alphas_cumprod, 1)
    assert taus == [ldm.n_steps - 1] and coefs[0][0] == pytest.approx(1.0) and coefs[0][1:] == pytest.approx((0, 0))


def test_evaluation_steps_spread_from_the_top_to_zero():
    assert evaluation_steps(200, 3) == [199, 100, 0] and evaluation_steps(200, 1) == [0]
    assert evaluation_steps(200, 4, first=60) == [60, 40, 20, 0]
    assert evaluation_steps(200, 200) == list(range(199, -1, -1))  # the paper: every step
    with pytest.raises(ValueError, match="outside"):
        evaluation_steps(200, 3, first=200)


def test_dcubed_returns_the_best_trajectory_it_evaluated(setup):
    skills, prob, mean_prob = setup
    seen = []
    res = DCubed(skills, prob, mean_prob, DCubedConfig(samples=2, eval_steps=2, seed=1)).run(progress=seen.append)
    assert res.actions.shape == (150, 16) and np.abs(res.actions).max() <= 1.0  # flip: fixed base, 16 joints
    assert res.evaluations == 2 * (2 + 1) - 1 == seen[-1].evaluations  # no mean rolled out at step 0
    best = [r.best_cost for r in seen]
    assert all(b1 <= b0 for b0, b1 in zip(best, best[1:])) and res.cost == best[-1]
    # the returned actions reproduce their recorded cost (the CPU simulator is deterministic) and no step's
    # candidates or mean did better
    # scored in the batch of B, decoded there with batch-size-dependent kernels: equal to float noise
    assert mean_prob.evaluate(res.actions[None])[0] == pytest.approx(res.cost, rel=1e-4)
    assert res.cost <= min(np.nanmin([r.batch_best, r.current_cost]) for r in seen)


def test_paper_return_value_is_the_best_mean(setup):
    skills, prob, mean_prob = setup
    seen = []
    cfg = DCubedConfig(samples=2, eval_steps=2, seed=1, return_best_evaluated=False)
    res = DCubed(skills, prob, mean_prob, cfg).run(progress=seen.append)
    assert res.cost == np.nanmin([r.current_cost for r in seen])  # C_best: the predicted means' costs only
    assert mean_prob.evaluate(res.actions[None])[0] == pytest.approx(res.cost, rel=1e-4)


def test_cancel_stops_after_the_current_step(setup):
    skills, prob, mean_prob = setup
    res = DCubed(skills, prob, mean_prob, DCubedConfig(samples=2, eval_steps=5)).run(should_stop=lambda: True)
    assert res.cancelled and len(res.history) == 1 and res.evaluations == 3
    assert np.all(np.isfinite(res.actions))


def test_wrong_batch_is_refused(setup):
    skills, prob, mean_prob = setup
    with pytest.raises(ValueError, match="candidates"):
        DCubed(skills, prob, mean_prob, DCubedConfig(samples=4))


def test_dcubed_strictly_improves_on_its_initial_best(setup):
    """From the quick profile's start (clean samples), the later evaluations beat the first batch's best."""
    skills, prob, mean_prob = setup
    seen = []
    cfg = DCubedConfig(samples=2, eval_steps=3, seed=0, start="samples", restart_step=100)
    DCubed(skills, prob, mean_prob, cfg).run(progress=seen.append)
    assert seen[-1].best_cost < seen[0].batch_best  # lower than the best of the initial samples


class CountingToy:
    """A cost that records every trajectory it is asked about (D-Cubed's problem interface)."""

    def __init__(self, n_envs):
        self.n_envs, self.horizon, self.d0_in_loop = n_envs, 150, 1.0
        self.spec = SimpleNamespace(n_hands=1, fixed_base=False)
        self.seen = []

    def evaluate(self, actions):
        self.seen.append(np.array(actions))
        return self.cost(actions)

    @staticmethod
    def cost(actions):
        return np.abs(actions).mean(axis=(1, 2))

    def costs(self, batches=None) -> np.ndarray:
        """The costs of every trajectory asked about (of `batches`, default all), in order."""
        return np.concatenate([self.cost(b) for b in (self.seen if batches is None else batches)])


def test_one_sample_without_selection_is_plain_ancestral_sampling():
    """B = 1, mu_best always the latest mean, all 200 trained steps: the returned trajectory is the decoding
    of the LDM's own ancestral sample drawn with the same seed (noise for noise)."""
    skills = load_skills("quick")
    cfg = DCubedConfig(samples=1, eval_steps=skills.n_steps, seed=5, clip_x0=None, select=False,
                       return_best_evaluated=False)
    res = DCubed(skills, CountingToy(1), CountingToy(1), cfg).run()
    z = skills.sample(1, torch.Generator().manual_seed(5))
    np.testing.assert_allclose(res.actions, skills.decode(z)[0].numpy(), atol=1e-5)
    # with selection the same run keeps a better mean and ends elsewhere
    selected = DCubed(skills, CountingToy(1), CountingToy(1), DCubedConfig(
        samples=1, eval_steps=skills.n_steps, seed=5, clip_x0=None, return_best_evaluated=False)).run()
    assert np.abs(selected.actions - res.actions).max() > 1e-3


@pytest.mark.parametrize("k", [3, 10])
def test_without_selection_any_number_of_evaluations_is_the_whole_reverse_process(k):
    """The sampler never jumps: B = 1 and no selection give the LDM's own 200-step ancestral sample for any K
    (the strided schedule's K = 3 collapsed it to a latent RMS of 0.27 against 0.84)."""
    skills = load_skills("quick")
    cfg = DCubedConfig(samples=1, eval_steps=k, seed=5, clip_x0=None, select=False, return_best_evaluated=False)
    res = DCubed(skills, CountingToy(1), CountingToy(1), cfg).run()
    z = skills.sample(1, torch.Generator().manual_seed(5))
    np.testing.assert_allclose(res.actions, skills.decode(z)[0].numpy(), atol=1e-5)
    assert res.evaluations == cfg.budget() == k * 2 - 1


class EqualCosts(CountingToy):
    def evaluate(self, actions):
        self.seen.append(np.array(actions))
        return np.zeros(len(actions))


def test_unselected_candidates_move_like_the_play_data(play):
    """With every cost equal nothing is selected for, and the last batch of candidates should be LDM samples:
    their mean |action| within 20% of the held-out play data's (the strided jump of K = 2 gave 0.019 against
    the play data's 0.101). At K = 2 the first evaluation is at step 199, so the candidates at step 0 are
    nearly independent samples."""
    skills = load_skills("quick")
    toy = EqualCosts(32)
    DCubed(skills, toy, EqualCosts(1), DCubedConfig(samples=32, eval_steps=2, seed=2)).run()
    ours, theirs = np.abs(toy.seen[-1]).mean(), np.abs(play[2].actions).mean()
    assert abs(ours - theirs) < 0.2 * theirs, (ours, theirs)
    collapsed = EqualCosts(32)
    DCubed(skills, collapsed, EqualCosts(1), DCubedConfig(samples=32, eval_steps=2, seed=2, schedule="strided")).run()
    assert np.abs(collapsed.seen[-1]).mean() < 0.5 * theirs  # what this test guards against


def test_the_first_evaluation_can_be_clean_samples():
    """start: samples rolls out B clean LDM samples first (the whole reverse process), then goes on from the
    best one re-noised to restart_step; the budget is spent exactly."""
    skills = load_skills("quick")
    cfg = DCubedConfig(samples=3, eval_steps=3, seed=4, clip_x0=None, start="samples", restart_step=60)
    toy, mean_toy = CountingToy(3), CountingToy(1)
    res = DCubed(skills, toy, mean_toy, cfg).run()
    np.testing.assert_allclose(toy.seen[0], plain_first(skills, clip=None), atol=1e-5)
    assert [r.diffusion_step for r in res.history] == [0, 60, 0]
    assert res.evaluations == cfg.budget() == 3 * 3 + 1 == sum(len(a) for a in toy.seen + mean_toy.seen)
    assert res.cost <= min(np.abs(a).mean() for a in toy.seen[0])  # never worse than the best first sample
    two_cfg = DCubedConfig(samples=3, eval_steps=2, seed=4, start="samples")
    two = DCubed(skills, CountingToy(3), CountingToy(1), two_cfg).run()
    assert [r.diffusion_step for r in two.history] == [0, 0] and two.evaluations == 6  # re-noised, carried to 0
    # fill_budget: what K whole evaluations leave of a budget goes to the first batch, and all of it is spent
    filled = DCubedConfig(samples=3, seed=4, start="samples", fill_budget=True).fit_budget(12)
    assert (filled.eval_steps, filled.first_batch(), filled.budget()) == (3, 5, 12)
    toy = CountingToy(5)
    res = DCubed(skills, toy, None, filled).run()
    assert [len(a) for a in toy.seen] == [5, 3, 4] and res.evaluations == 12  # first, B, B at step 0 + the mean
    with pytest.raises(ValueError, match="simulates 3 candidates, D-Cubed samples 5"):
        DCubed(skills, CountingToy(3), None, filled)
    # the extra first samples come on top of B's own: where none of them is best, the run is B's
    plain = DCubed(skills, CountingToy(3), None, DCubedConfig(samples=3, eval_steps=3, seed=4, start="samples")).run()
    losing = LosingExtras(5, 3)
    again = DCubed(skills, losing, None, filled).run()
    np.testing.assert_allclose(losing.seen[0][:3], plain_first(skills), atol=1e-5)
    np.testing.assert_allclose(again.actions, plain.actions, atol=1e-4)
    assert again.evaluations == 12 and plain.evaluations == 10
    # first_share: the first batch takes at least that share of the budget, fewer evaluations the rest
    shared = DCubedConfig(samples=3, seed=4, start="samples", fill_budget=True, first_share=0.5).fit_budget(12)
    assert (shared.eval_steps, shared.first_batch(), shared.budget()) == (2, 9, 12)  # 9 first, then B at step 0
    toy = CountingToy(9)
    assert [len(a) for a in (DCubed(skills, toy, None, shared).run(), toy)[1].seen] == [9, 3]
    with pytest.raises(ValueError, match="first_share"):
        DCubedConfig(start="samples", first_share=0.3)  # a share of the budget is a way of filling it
    with pytest.raises(ValueError, match="start"):
        DCubedConfig(start="later")
    with pytest.raises(ValueError, match="first_samples adds to the B = 3"):  # a smaller first batch was ignored
        DCubedConfig(samples=3, start="samples", first_samples=2)


class LosingExtras(CountingToy):
    """CountingToy whose first batch's candidates beyond the first `keep` cost more than any other."""

    def __init__(self, n_envs, keep):
        super().__init__(n_envs)
        self.keep = keep

    def evaluate(self, actions):
        costs = super().evaluate(actions)
        if len(self.seen) == 1:
            costs[self.keep:] += 10.0
        return costs


def plain_first(skills, clip=DCubedConfig.clip_x0):
    """The first batch of seed 4, B = 3: three clean samples of the LDM, x0 clipped as the run clips it
    (DCubedConfig's 3 by default: 15% of the shipped LDM's samples reach past 3 somewhere, and an LDM trained on
    command play, docs/skills.md, half of them)."""
    return skills.decode(skills.sample(3, torch.Generator().manual_seed(4), clip)).numpy()


def test_the_first_batch_can_mix_in_the_vae_prior():
    """first_iid: the last candidates of the first batch are iid N(0, I) skill latents (the VAE's prior, from a
    generator of their own) in place of LDM samples; the others are the LDM samples a run without them draws,
    and the budget is the same."""
    skills = load_skills("quick")
    mixed = DCubedConfig(samples=3, seed=4, start="samples", fill_budget=True, first_iid=2).fit_budget(12)
    toy = CountingToy(5)
    res = DCubed(skills, toy, None, mixed).run()
    assert [len(a) for a in toy.seen] == [5, 3, 4] and res.evaluations == 12
    np.testing.assert_allclose(toy.seen[0][:3], plain_first(skills), atol=1e-5)
    shape = (2, 1, skills.n_latents, skills.latent_dim)
    iid = torch.randn(shape, generator=torch.Generator().manual_seed(stream_seed(4, IID_STREAM)))
    np.testing.assert_allclose(toy.seen[0][3:], skills.decode(iid.reshape(-1, *iid.shape[2:])).numpy(), atol=1e-5)
    # a stream of its own: not the run's (torch keeps a seed's low 32 bits, so 4 + 2^32 would have been)
    assert not torch.equal(iid, torch.randn(shape, generator=torch.Generator().manual_seed(4)))
    assert DCubedConfig(samples=3, start="samples", first_iid=9).first_iid_count() == 3  # at most the whole batch
    with pytest.raises(ValueError, match="first_iid"):
        DCubedConfig(first_iid=2)  # the paper's start has no first batch of clean samples


def test_the_first_batch_can_draw_from_a_second_ldm_over_the_same_vae(tmp_path):
    """first_second_ldm: that many of the first batch's candidates (before the iid ones) are clean samples of a
    second LDM over the same VAE (its own generator), converted from its normalisation to the LDM's; the others
    are the LDM samples a run without them draws, and the budget is the same. An LDM of another VAE is refused."""
    skills = load_skills("quick")
    second = load_second_ldm(shipped_dir("quick") / "ldm.pt", skills)
    second.ldm.latent_mean += 0.5  # its own statistics: the conversion must undo them
    second.ldm.latent_std *= 2.0
    cfg = DCubedConfig(samples=3, seed=4, start="samples", fill_budget=True, first_second_ldm=1,
                       first_iid=1).fit_budget(12)
    toy = CountingToy(5)
    res = DCubed(skills, toy, None, cfg, second_ldm=second).run()
    assert [len(a) for a in toy.seen] == [5, 3, 4] and res.evaluations == 12
    np.testing.assert_allclose(toy.seen[0][:3], plain_first(skills), atol=1e-5)
    z = second.sample(1, torch.Generator().manual_seed(stream_seed(4, SECOND_LDM_STREAM)), cfg.clip_x0)
    theirs = second.decode(z).numpy()  # the second LDM's sample, decoded in its own units
    np.testing.assert_allclose(toy.seen[0][3], theirs[0], atol=1e-4)
    assert np.abs(toy.seen[0][3] - toy.seen[0][:3]).max() > 0.05  # not one of the LDM's samples
    iid = torch.randn((1, 1, skills.n_latents, skills.latent_dim),
                      generator=torch.Generator().manual_seed(stream_seed(4, IID_STREAM)))
    np.testing.assert_allclose(toy.seen[0][4], skills.decode(iid[:, 0]).numpy()[0], atol=1e-5)  # iid ones last
    with pytest.raises(ValueError, match="second LDM"):
        DCubed(skills, CountingToy(5), None, cfg)
    with pytest.raises(ValueError, match="first_second_ldm"):
        DCubedConfig(first_second_ldm=2)  # the paper's start has no first batch of clean samples
    other = ckpt.load(shipped_dir("quick") / "ldm.pt", "ldm")
    other["vae_hash"] = "0" * 64
    ckpt.save(tmp_path / "ldm.pt", other)
    with pytest.raises(ckpt.CheckpointError, match="another VAE"):
        load_second_ldm(tmp_path / "ldm.pt", skills)


class RoundZeroFavoured(CountingToy):
    """CountingToy whose first three evaluations (round 0 of a 12-rollout round) cost 10 less than any other."""

    def evaluate(self, actions):
        costs = super().evaluate(actions)
        return costs - 10.0 if len(self.seen) <= 3 else costs


def test_rounds_can_draw_their_whole_first_batch_from_a_second_ldm():
    """second_ldm_rounds: those rounds are the second LDM's own -- every first-batch candidate its sample (its own
    stream of the round's seed), the refinement of the round's own best -- and the other rounds draw what a run
    without it draws."""
    skills = load_skills("quick")
    second = load_second_ldm(shipped_dir("quick") / "ldm.pt", skills)
    second.ldm.latent_mean += 0.5  # other statistics, so its samples differ from the LDM's
    kw = dict(samples=3, seed=4, start="samples", fill_budget=True, restarts=2)
    plain, mixed = CountingToy(5), CountingToy(5)
    DCubed(skills, plain, None, DCubedConfig(**kw).fit_budget(24)).run()
    cfg = DCubedConfig(**kw, second_ldm_rounds=(1,)).fit_budget(24)
    res = DCubed(skills, mixed, None, cfg, second_ldm=second).run()
    assert res.evaluations == 24 and [len(a) for a in mixed.seen] == [len(a) for a in plain.seen]
    first = len(mixed.seen) // 2  # round 1's first evaluation
    np.testing.assert_allclose(mixed.seen[0], plain.seen[0], atol=1e-6)  # round 0: the LDM's own first batch
    z = second.sample(5, torch.Generator().manual_seed(stream_seed(round_seed(4, 1), SECOND_LDM_STREAM)), cfg.clip_x0)
    np.testing.assert_allclose(mixed.seen[first], second.decode(z).numpy(), atol=1e-4)  # round 1: all the second's
    assert cfg.first_second_ldm_count(0) == 0 and cfg.first_second_ldm_count(1) == 5
    # the round refines its own best, not the pool's: round 0 is made far cheaper, yet round 1's refinement
    # (re-noised to step 10: close to its centre) gathers round 1's best candidate, and round 0's best is returned
    toy = RoundZeroFavoured(5)
    cfg = DCubedConfig(**dict(kw, restart_step=10), second_ldm_rounds=(1,)).fit_budget(24)
    res = DCubed(skills, toy, None, cfg, second_ldm=second).run()
    own_best = toy.seen[first][np.argmin(toy.cost(toy.seen[first]))]
    pool_best = np.concatenate(toy.seen[:first])[np.argmin(toy.costs(toy.seen[:first]))]
    refined = toy.seen[first + 1]
    assert np.abs(refined - own_best).mean() < 0.5 * np.abs(refined - pool_best).mean()
    assert res.cost == pytest.approx(toy.costs(toy.seen[:first]).min() - 10.0)
    best = [h.best_cost for h in res.history]
    assert best == sorted(best, reverse=True)  # the best so far never goes back up in the record
    with pytest.raises(ValueError, match="second_ldm_rounds"):
        DCubedConfig(second_ldm_rounds=(1,))  # the paper's start has no first batch of clean samples
    with pytest.raises(ValueError, match="second LDM"):
        DCubed(skills, CountingToy(5), None, cfg)


def test_a_second_ldm_kept_for_rounds_draws_nothing_in_a_run_of_one_round(monkeypatch):
    """second_ldm_in_rounds: a budget of one round runs exactly as without the second LDM (none is needed, and its
    settings leave the rows' digest alone); a budget of rounds draws its share in every round."""
    from dcubed_ros.optim import planning

    skills = load_skills("quick")
    second = load_second_ldm(shipped_dir("quick") / "ldm.pt", skills)
    second.ldm.latent_mean += 0.5  # other statistics, so its samples differ from the LDM's
    kw = dict(samples=3, seed=4, start="samples", fill_budget=True, run_budget=12)
    share = dict(first_second_ldm=2, follow_best_prior=True, second_ldm_in_rounds=True)
    plain, one = CountingToy(5), CountingToy(5)
    DCubed(skills, plain, None, DCubedConfig(**kw).fit_budget(12)).run()
    cfg = DCubedConfig(**kw, **share).fit_budget(12)
    assert not cfg.uses_second_ldm() and cfg.first_second_ldm_count(0) == 0
    DCubed(skills, one, None, cfg).run()  # no second LDM given, none needed
    assert len(one.seen) == len(plain.seen) and all(np.array_equal(a, b) for a, b in zip(one.seen, plain.seen))
    rounds = DCubedConfig(**kw, **share).fit_budget(24)
    assert rounds.restarts == 2 and rounds.uses_second_ldm() and rounds.first_second_ldm_count(1) == 2
    with pytest.raises(ValueError, match="second LDM"):
        DCubed(skills, CountingToy(5), None, rounds)
    both, alone = CountingToy(5), CountingToy(5)
    DCubed(skills, both, None, rounds, second_ldm=second).run()
    DCubed(skills, alone, None, DCubedConfig(**kw).fit_budget(24)).run()
    assert not np.allclose(both.seen[0][3:], alone.seen[0][3:], atol=1e-3)  # its samples in the first batch
    # the rows' digest: at one round the second LDM's settings are not read, in rounds they are
    base = dict(planning.optimiser_settings("dcubed", "quick"))
    base = {k: v for k, v in base.items() if k not in planning.SECOND_LDM_SETTINGS}
    with_share = dict(base, second_ldm="ldm_command.pt", **share)
    digests = {}
    for name, settings in (("base", base), ("share", with_share)):
        monkeypatch.setattr(planning, "optimiser_settings", lambda method, profile, s=settings: dict(s))
        digests[name] = [planning.settings_digest("dcubed", "quick", "rope", budget=b) for b in (30, 90)]
    assert digests["base"][0] == digests["share"][0] and digests["base"][1] != digests["share"][1]


def test_a_plan_loads_the_second_ldm_its_settings_name():
    """optim.dcubed.second_ldm names the second LDM's checkpoint in the skills' folder; a config that draws from a
    second LDM without naming one is refused with what to set."""
    from dcubed_ros.optim.planning import second_ldm_of

    skills = load_skills("quick")
    assert second_ldm_of(DCubedConfig(start="samples"), skills) is None
    cfg = DCubedConfig(start="samples", second_ldm_rounds=(1,), second_ldm="ldm.pt")
    second = second_ldm_of(cfg, skills)
    assert second.vae is skills.vae and second.files[-1] == shipped_dir("quick") / "ldm.pt"
    with pytest.raises(ValueError, match="optim.dcubed.second_ldm"):
        second_ldm_of(DCubedConfig(start="samples", second_ldm_rounds=(1,)), skills)
    with pytest.raises(ckpt.CheckpointError, match="nothing.pt"):
        second_ldm_of(DCubedConfig(start="samples", first_second_ldm=2, second_ldm="nothing.pt"), skills)


class FavouredRange(CountingToy):
    """CountingToy whose first batch's candidates outside [lo, hi) cost more than any other."""

    def __init__(self, n_envs, lo, hi):
        super().__init__(n_envs)
        self.lo, self.hi = lo, hi

    def evaluate(self, actions):
        costs = super().evaluate(actions)
        if len(self.seen) == 1:
            outside = np.ones(len(costs), dtype=bool)
            outside[self.lo:self.hi] = False
            costs[outside] += 10.0
        return costs


def test_the_refinement_can_follow_the_prior_that_drew_the_best_sample():
    """follow_best_prior: where the second LDM drew the best first candidate, the later evaluations are carried
    by the second LDM (in the first's units: ReframedLDM); where the LDM drew it, the run is the one without."""
    skills = load_skills("quick")
    second = load_second_ldm(shipped_dir("quick") / "ldm.pt", skills)
    second.ldm.latent_mean += 0.5  # another LDM's statistics: its steps differ from the LDM's in the LDM's units
    second.ldm.latent_std *= 2.0
    frame = ReframedLDM(second.ldm, skills.ldm)
    z = torch.randn(2, skills.n_latents, skills.latent_dim, generator=torch.Generator().manual_seed(0))
    np.testing.assert_allclose(skills.decode(frame.to_frame(z)), second.decode(z), atol=1e-5)  # one latent, two units
    mean, var, _ = frame.posterior(frame.to_frame(z), 50, 3.0)
    own_mean, own_var, _ = second.ldm.posterior(z, 50, 3.0)
    np.testing.assert_allclose(frame.to_own(mean), own_mean, atol=1e-5)
    np.testing.assert_allclose(var, own_var * frame.scale ** 2, rtol=1e-6)
    runs = {}
    for follow in (False, True):
        for lo, hi in ((3, 5), (0, 3)):  # the second LDM's two candidates win the first batch, or the LDM's three
            cfg = DCubedConfig(samples=3, seed=4, start="samples", fill_budget=True, first_second_ldm=2,
                               follow_best_prior=follow).fit_budget(12)
            toy = FavouredRange(5, lo, hi)
            res = DCubed(skills, toy, None, cfg, second_ldm=second).run()
            assert res.evaluations == 12
            runs[follow, lo] = toy.seen
    np.testing.assert_allclose(runs[True, 0][1], runs[False, 0][1], atol=1e-6)  # the LDM's sample won: no switch
    assert np.abs(runs[True, 3][1] - runs[False, 3][1]).max() > 0.01  # the second LDM's won: it carries them
    with pytest.raises(ValueError, match="follow_best_prior"):
        DCubedConfig(start="samples", follow_best_prior=True)  # nothing to follow without a second LDM


def test_the_first_batch_can_be_screened_on_a_cheaper_simulator():
    """screen: the first batch's clean samples are rolled out on the screening problem (charged screen_cost
    each), and only the screen_keep lowest-cost of them are rolled out for real as the first evaluation; the
    first B screened are the samples a run without screening draws, the budget is the same and spent."""
    skills = load_skills("quick")
    cfg = DCubedConfig(samples=3, seed=4, start="samples", fill_budget=True, screen=True, screen_keep=2,
                       screen_cost=0.25).fit_budget(12)
    # without screening the first batch is 5 (test above); 5 - 2 kept, at 0.25 a screening rollout, screens 12
    assert (cfg.eval_steps, cfg.screen_samples, cfg.first_batch(), cfg.first_charge(), cfg.budget()) == (3, 12, 2, 5, 12)
    screen, toy = CountingToy(12), CountingToy(4)
    res = DCubed(skills, toy, None, cfg, screen_problem=screen).run()
    assert [len(a) for a in screen.seen] == [12] and [len(a) for a in toy.seen] == [2, 3, 4]
    np.testing.assert_allclose(screen.seen[0][:3], plain_first(skills), atol=1e-5)
    order = np.argsort(screen.costs())
    np.testing.assert_allclose(toy.seen[0], screen.seen[0][order[:2]], atol=1e-6)  # the two best, best first
    assert res.evaluations == pytest.approx(12.0)
    assert res.cost <= toy.costs([toy.seen[0]]).min()
    with pytest.raises(ValueError, match="screening 12 candidates needs a screening problem"):
        DCubed(skills, toy, None, cfg)
    with pytest.raises(ValueError, match="screen is the first batch"):
        DCubedConfig(screen=True)  # the paper's start has no first batch of clean samples
    with pytest.raises(ValueError, match="screen_keep must be 1 to B = 3"):
        DCubedConfig(samples=3, start="samples", screen=True, screen_keep=4)
    # a budget that leaves too little to screen more than B runs unscreened
    small = DCubedConfig(samples=3, start="samples", fill_budget=True, screen=True, screen_cost=0.5).fit_budget(10)
    assert not small.screening() and small.first_batch() == small.first_samples


def test_every_evaluation_can_be_screened_for_the_rollouts_b_real_ones_cost():
    """screen_every: each evaluation after the first draws as many candidates as its B real rollouts pay for
    when screen_keep stay real, screens them all, and rolls out only the screen_keep best of them for real (the
    pending mean beside them); what is returned is a real rollout, and the budget is the same and spent."""
    skills = load_skills("quick")
    cfg = DCubedConfig(samples=3, seed=4, start="samples", fill_budget=True, screen=True, screen_keep=2,
                       screen_cost=0.25, screen_every=True).fit_budget(12)
    # B = 3 real rollouts pay for 2 real ones and (3 - 2) / 0.25 = 4 screened: 4 candidates, charged 3
    assert (cfg.eval_steps, cfg.screen_samples, cfg.later_batch(), cfg.later_charge(), cfg.budget()) == (3, 12, 4, 3, 12)
    screen, toy = CountingToy(12), CountingToy(4)
    res = DCubed(skills, toy, None, cfg, screen_problem=screen).run()
    assert [len(a) for a in screen.seen] == [12, 4, 4] and [len(a) for a in toy.seen] == [2, 2, 3]
    for k in (1, 2):  # the later evaluations roll out their screen's two best, best first (then the mean)
        best = np.argsort(screen.cost(screen.seen[k]), kind="stable")[:2]
        np.testing.assert_allclose(toy.seen[k][:2], screen.seen[k][best], atol=1e-6)
    assert res.evaluations == pytest.approx(12.0)
    assert res.cost == pytest.approx(toy.costs().min())  # the best real rollout, never a screened one
    with pytest.raises(ValueError, match="screening 12 candidates"):
        DCubed(skills, toy, None, cfg, screen_problem=CountingToy(4))
    with pytest.raises(ValueError, match="screen_every screens the later evaluations"):
        DCubedConfig(samples=3, start="samples", screen_every=True)
    # where B real rollouts pay for no more candidates than B, the later evaluations stay unscreened
    dear = DCubedConfig(samples=3, start="samples", screen=True, screen_cost=0.5, screen_every=True)
    assert not dear.screens_later() and dear.later_batch() == 3 and dear.later_charge() == 3


def test_later_evaluations_of_fewer_samples_refine_the_same_first_batch_more_often():
    """later_samples: the evaluations after the first take fewer candidates, so the budget pays for more of them
    (at the quick profile's 30: four evaluations of 8 screened where there were three of 17), the first batch
    is the one the plain config draws, and the run is charged within its budget."""
    kw = dict(samples=8, start="samples", fill_budget=True, screen=True, screen_every=True, screen_cost=0.35)
    plain, deep = DCubedConfig(**kw).fit_budget(30), DCubedConfig(**kw, later_samples=5).fit_budget(30)
    assert (plain.eval_steps, plain.screen_samples, plain.later_batch(), plain.budget()) == (3, 31, 17, 29.75)
    assert (deep.eval_steps, deep.screen_samples, deep.later_batch(), deep.budget()) == (4, 31, 8, 29.25)
    skills = load_skills("quick")
    seen = {}
    for name, cfg in (("plain", plain), ("deep", deep)):
        cfg.seed = 4
        screen, toy = CountingToy(cfg.screen_envs()), CountingToy(cfg.samples + 1)
        res = DCubed(skills, toy, None, cfg, screen_problem=screen).run()
        assert res.evaluations == pytest.approx(cfg.budget())
        seen[name] = screen.seen
    assert [len(a) for a in seen["plain"]] == [31, 17, 17] and [len(a) for a in seen["deep"]] == [31, 8, 8, 8]
    np.testing.assert_array_equal(seen["deep"][0], seen["plain"][0])  # the same first batch
    with pytest.raises(ValueError, match="later_samples"):
        DCubedConfig(samples=3, later_samples=4)


def test_the_screening_simulator_is_coarser_and_scores_the_start_as_the_quick_one_does():
    """Problem(screen=True): the profile's screen_sim (coarser grid, fewer particles) with the same goal; the
    start's in-loop distance to the goal is the quick simulator's to within a tenth."""
    from dcubed_ros import config

    settings = config.profile("quick")["screen_sim"]
    fine = Problem("folding", 0, "quick", n_envs=1, arch="cpu")
    coarse = Problem("folding", 0, "quick", n_envs=1, arch="cpu", screen=True)
    try:
        assert coarse.sim.N == settings["particles"] < fine.sim.N
        assert coarse.sim.mpm.n_grid == settings["n_grid"] < fine.sim.mpm.n_grid
        np.testing.assert_array_equal(coarse.goal, fine.goal)
        assert coarse.d0_in_loop == pytest.approx(fine.d0_in_loop, rel=0.1)
    finally:
        fine.close(), coarse.close()


class TwoHandToy(CountingToy):
    def __init__(self, n_envs):
        super().__init__(n_envs)
        self.spec = SimpleNamespace(n_hands=2, fixed_base=False)


def test_coupled_candidates_move_the_second_hand_as_the_mirror_image_of_the_first():
    """coupled_hands: in every batch that share of the candidates (spread evenly) drive the second hand with the
    first hand's skill trajectory reflected across an x-plane (x translation and the y, z rotation components
    negated, fingers as they are); the others keep their own, and off, nothing is mirrored."""
    from dcubed_ros.optim.latents import MIRROR_X

    skills = load_skills("quick")
    cfg = DCubedConfig(samples=4, eval_steps=3, seed=2, start="samples", coupled_hands=0.5)
    assert cfg.coupled(4) == [1, 3] and DCubedConfig(coupled_hands=1.0).coupled(3) == [0, 1, 2]
    toy = TwoHandToy(5)
    DCubed(skills, toy, None, cfg).run()
    mirror = MIRROR_X.numpy()
    for batch in toy.seen:
        first, second = batch[..., :22], batch[..., 22:]
        for b in range(4):
            same = np.abs(second[b] - first[b] * mirror).max() < 1e-6
            assert same == (b in (1, 3)), (b, len(toy.seen))
    assert np.abs(toy.seen[0][1, :, 16]).max() > 0.05  # there was a wrist motion to mirror
    off = TwoHandToy(5)
    DCubed(skills, off, None, DCubedConfig(samples=4, eval_steps=3, seed=2, start="samples")).run()
    a = off.seen[0]
    assert all(np.abs(a[b, :, 22:] - a[b, :, :22] * mirror).max() > 1e-3 for b in range(4))
    with pytest.raises(ValueError, match="coupled_hands"):
        DCubedConfig(coupled_hands=1.5)


def test_a_plan_request_sets_coupled_hands_for_the_methods_that_have_it_and_refuses_it_elsewhere():
    """The planner's coupled_hands parameter reaches D-Cubed's and a baseline's settings; unset, the profile's
    stands; outside [0, 1], or for a method without the option, the request is refused before anything runs."""
    from dataclasses import fields

    from dcubed_ros.optim.baselines import BASELINES
    from dcubed_ros.optim.planning import (COUPLING_METHODS, DCUBED_VARIANTS, METHODS, InvalidRequest, PlanRequest,
                                           baseline_config, check_request, dcubed_config)

    # the cheap list check_request reads is the methods whose settings have the option
    config_of = {m: DCubedConfig if m in DCUBED_VARIANTS else BASELINES[m][0] for m in METHODS}
    assert set(COUPLING_METHODS) == {m for m, c in config_of.items() if "coupled_hands" in {f.name for f in fields(c)}}

    bun = dict(task="bun", goal_index=0, budget=30)
    assert dcubed_config(PlanRequest(**bun)).coupled_hands == 0.5  # the quick profile's
    assert dcubed_config(PlanRequest(**bun, coupled_hands=0.0)).coupled_hands == 0.0
    assert baseline_config(PlanRequest(**bun, method="mppi", coupled_hands=0.25)).coupled_hands == 0.25
    check_request(PlanRequest(**bun, method="diffusion_es", coupled_hands=1.0))
    for share, method in ((1.5, "dcubed"), (-0.5, "dcubed"), (float("nan"), "mppi"), (0.5, "grad_opt")):
        with pytest.raises(InvalidRequest, match="coupled_hands"):
            check_request(PlanRequest(**bun, method=method, coupled_hands=share))


def test_restarts_split_the_budget_into_rounds_that_pool_their_first_batches():
    """restarts: the first round is the run the split budget alone makes; the next ones draw a first batch of
    their own (another seed) but refine the best latents found so far, of any round; steps are numbered on
    through them, and the lowest-cost trajectory of all is returned."""
    skills = load_skills("quick")
    cfg = DCubedConfig(samples=2, eval_steps=2, seed=3, start="samples", fill_budget=True).fit_budget(6)
    split = DCubedConfig(samples=2, eval_steps=2, seed=3, start="samples", fill_budget=True, restarts=3).fit_budget(18)
    assert (split.eval_steps, split.first_samples, split.budget()) == (cfg.eval_steps, cfg.first_samples, 18)
    quick = DCubedConfig(samples=8, start="samples", fill_budget=True, run_budget=30)
    assert [quick.fit_budget(b).restarts for b in (30, 59, 60, 90)] == [1, 1, 2, 3]
    assert quick.first_samples == 13 and quick.budget() == 90  # three of the budget-30 run
    one, three = CountingToy(cfg.first_batch()), CountingToy(cfg.first_batch())
    res1 = DCubed(skills, one, None, cfg).run()
    seen = []
    res3 = DCubed(skills, three, None, split).run(progress=seen.append)
    n = len(one.seen)
    assert len(three.seen) == 3 * n and all(np.array_equal(a, b) for a, b in zip(one.seen, three.seen[:n]))
    assert not np.allclose(three.seen[0], three.seen[n])  # the second run draws its own first batch
    assert res3.evaluations == 3 * res1.evaluations == seen[-1].evaluations
    assert [r.step for r in seen] == list(range(1, len(seen) + 1)) and seen[-1].total_steps == len(seen)
    every = three.costs()
    assert res3.cost == pytest.approx(every.min()) and res3.cost <= res1.cost
    # round 2 alone: the run of its derived seed draws the same first batch, but the round refines the best of
    # round 1 where that beats its own first batch (its later candidates then differ from the lone run's)
    alone_cfg = DCubedConfig(samples=2, eval_steps=2, seed=stream_seed(3, RESTART_STREAM), start="samples",
                             fill_budget=True).fit_budget(6)
    alone = CountingToy(cfg.first_batch())
    DCubed(skills, alone, None, alone_cfg).run()
    np.testing.assert_array_equal(alone.seen[0], three.seen[n])
    round_1_best = three.costs(three.seen[:n]).min()
    assert alone.costs(alone.seen[:1]).min() > round_1_best  # so the round refines round 1's best
    assert not np.allclose(alone.seen[1], three.seen[n + 1])
    stopped = DCubed(skills, CountingToy(cfg.first_batch()), None, split).run(should_stop=lambda: True)
    assert stopped.cancelled and len(stopped.history) == 1
    with pytest.raises(ValueError, match="restarts"):
        DCubedConfig(restarts=0)


def test_rounds_without_a_fresh_first_batch_refine_the_best_so_far(monkeypatch):
    """fresh_rounds: false -- the first round is a whole run, each later one only re-noises the best latents so
    far and refines them (no first batch of its own); the rollouts saved make more rounds, the remainder goes
    to the first batch, the budget is spent exactly and the steps are numbered on through the rounds."""
    quick = DCubedConfig(samples=8, start="samples", fill_budget=True, run_budget=30, fresh_rounds=False)
    assert [quick.fit_budget(b).restarts for b in (30, 59, 60, 90)] == [1, 1, 2, 4]
    assert (quick.first_samples, quick.budget()) == (22, 90)  # 22 + 8 + 1 + 8, then three rounds of 8 + 1 + 8
    assert [quick.round_rollouts(r) for r in range(4)] == [39, 17, 17, 17]
    skills = load_skills("quick")
    cfg = DCubedConfig(samples=2, eval_steps=3, seed=3, start="samples", fill_budget=True, restarts=3,
                       fresh_rounds=False).fit_budget(24)
    assert (cfg.eval_steps, cfg.restarts, cfg.budget()) == (3, 4, 24)
    toy, seen, starts = CountingToy(cfg.first_batch()), [], []

    class Watched(DCubed):  # records what each re-noising starts from
        def _renoised_best(self, i):
            starts.append((i, self._best[1], toy.costs().min()))
            return super()._renoised_best(i)

    res = Watched(skills, toy, None, cfg).run(progress=seen.append)
    assert res.evaluations == 24 == seen[-1].evaluations
    # the first batch (4), step 100's B, step 0's B with step 100's mean; then each round without a first batch
    assert [len(b) for b in toy.seen] == [cfg.first_batch(), 2, 3] + [2, 3] * 3
    assert [r.step for r in seen] == list(range(1, 10)) and seen[-1].total_steps == 9
    assert [r.diffusion_step for r in seen] == [0, 100, 0] + [100, 0] * 3
    # every round re-noises to step 100 the lowest-cost latents of everything rolled out before it
    assert [i for i, _, _ in starts] == [100] * 4
    assert all(best == pytest.approx(lowest) for _, best, lowest in starts)
    every = toy.costs()
    assert res.cost == pytest.approx(every.min())
    with pytest.raises(ValueError, match="fresh_rounds"):
        DCubedConfig(fresh_rounds=False)  # the paper's start has no first batch to leave out
    # the setting is part of a row's settings where it changes the run (90), not at 30 (one round)
    from dcubed_ros import config
    from dcubed_ros.optim.planning import settings_digest
    plain = {b: settings_digest("dcubed", "quick", "bun", budget=b) for b in (30, 90)}
    prof = config.profile("quick")
    optim = {**prof["optim"], "dcubed": {**prof["optim"]["dcubed"], "fresh_rounds": not quick.fresh_rounds}}
    monkeypatch.setattr(config, "profile", lambda name: {**prof, "optim": optim})
    assert settings_digest("dcubed", "quick", "bun", budget=30) == plain[30]
    assert settings_digest("dcubed", "quick", "bun", budget=90) != plain[90]


def test_the_mean_rolls_out_with_the_next_batch_and_changes_nothing():
    """Where the problem has room for B + 1, each predicted mean is rolled out with the next step's candidates
    instead of alone: the same trajectory, cost, rollouts and per-step record as a run with a mean problem of
    its own; a run cancelled with a mean still waiting rolls it out before it returns."""
    skills = load_skills("quick")
    cfg = DCubedConfig(samples=3, eval_steps=4, seed=6)
    alone = DCubed(skills, CountingToy(3), CountingToy(1), cfg).run()
    toy = CountingToy(4)
    batched = DCubed(skills, toy, None, cfg).run()
    assert [len(a) for a in toy.seen] == [3, 4, 4, 4]
    np.testing.assert_allclose(batched.actions, alone.actions, atol=1e-6)
    assert batched.evaluations == alone.evaluations == cfg.budget() == 15
    assert batched.cost == pytest.approx(alone.cost, rel=1e-6)
    np.testing.assert_allclose([r.current_cost for r in batched.history], [r.current_cost for r in alone.history],
                               rtol=1e-6)  # nan at step 0 in both
    toy = CountingToy(4)
    stopped = DCubed(skills, toy, None, cfg).run(should_stop=lambda: True)
    assert [len(a) for a in toy.seen] == [3, 1] and stopped.evaluations == 4 and stopped.cancelled
    assert np.isfinite(stopped.history[-1].current_cost)


def test_scoring_the_clean_prediction_rolls_out_x0_of_each_candidate_and_of_the_mean():
    """score: x0 -- an evaluation at a step i > 0 rolls out the decoded clean prediction x0(z_i) of each
    candidate (and of the predicted mean, x0(mu_i) at i - 1), spends the same rollouts as the paper's scoring,
    and returns the best trajectory it rolled out."""
    skills = load_skills("quick")
    cfg = DCubedConfig(samples=3, eval_steps=3, seed=4, start="samples", restart_step=60, score="x0")
    toy = CountingToy(4)
    planner = DCubed(skills, toy, None, cfg)
    cleaned, clean = [], planner._clean
    planner._clean = lambda z, i: cleaned.append((i, clean(z, i))) or cleaned[-1][1]
    res = planner.run()
    assert [i for i, _ in cleaned] == [60, 59]  # the candidates at step 60, then their best's mean at 59
    decoded = lambda z: skills.decode(z.reshape(-1, *z.shape[2:])).numpy()
    np.testing.assert_allclose(toy.seen[1], decoded(cleaned[0][1]), atol=1e-5)      # B candidates, step 60
    np.testing.assert_allclose(toy.seen[2][-1], decoded(cleaned[1][1])[0], atol=1e-5)  # the mean, with step 0's
    assert res.evaluations == cfg.budget() == DCubedConfig(samples=3, eval_steps=3, start="samples").budget()
    rolled = np.concatenate(toy.seen)
    costs = toy.costs()
    assert res.cost == pytest.approx(costs.min()) and np.allclose(res.actions, rolled[costs.argmin()], atol=1e-5)
    with pytest.raises(ValueError, match="score"):
        DCubedConfig(score="noisier")
    with pytest.raises(ValueError, match="strided"):
        DCubedConfig(schedule="strided", score="x0")


def test_the_strided_sampler_stays_for_the_ablation():
    skills = load_skills("quick")
    cfg = DCubedConfig(samples=2, eval_steps=3, seed=1, schedule="strided")
    res = DCubed(skills, CountingToy(2), CountingToy(1), cfg).run()
    assert [r.diffusion_step for r in res.history] == [199, 100, 0] and res.evaluations == cfg.budget() == 9


class ToyGradient(CountingToy):
    """CountingToy's cost as a torch function too (DifferentiableProblem's interface)."""

    def costs(self, actions):
        self.seen.append(actions.detach().numpy())
        return actions.abs().mean(dim=(1, 2))


def test_gradient_guided_ablation_charges_its_gradient_rollouts_and_moves_the_centre():
    skills = load_skills("quick")
    cfg = DCubedConfig(samples=2, eval_steps=4, seed=3, guidance_scale=50.0)
    assert [cfg.guided(k, 4) for k in (1, 2, 3, 4)] == [False, False, True, False]  # second half, not the last
    assert cfg.rollouts(4) == 4 * 3 - 1 + 1 and cfg.steps_for_budget(12) == 4 and cfg.steps_for_budget(11) == 3
    grad_problem, guided, plain = ToyGradient(1), CountingToy(2), CountingToy(2)
    res = DCubed(skills, guided, CountingToy(1), cfg, grad_problem).run()
    assert res.evaluations == 12 and len(grad_problem.seen) == 1
    DCubed(skills, plain, CountingToy(1), DCubedConfig(samples=2, eval_steps=4, seed=3)).run()
    assert np.abs(guided.seen[-1] - plain.seen[-1]).max() > 1e-4  # the last batch came from a guided centre
    with pytest.raises(ValueError, match="differentiable problem"):
        DCubed(skills, CountingToy(2), CountingToy(1), cfg)
    # a gradient rollout is charged the profile's gradient_rollout_cost plain ones: budgets are compute
    costly = DCubedConfig(samples=2, eval_steps=4, seed=3, guidance_scale=50.0, gradient_cost=6.0)
    assert costly.rollouts(4) == 4 * 3 - 1 + 6 and costly.steps_for_budget(14) == 3 and costly.steps_for_budget(13) == 2
    res = DCubed(skills, CountingToy(2), CountingToy(1), costly, ToyGradient(1)).run()
    assert res.evaluations == 17 and res.gradient_rollouts == 1 and res.gradient_cost == 6.0


def test_the_raw_action_ablation_plans_through_the_planner():
    from dcubed_ros.optim.planning import PlanRequest, make_plan

    plan = make_plan(PlanRequest("flip", 2, "dcubed_raw", "quick", seed=0, budget=3, arch="cpu", samples=2))
    # one evaluation of clean samples (K = 1), the first batch filled to the whole budget (fill_budget)
    assert plan.evaluations == 3 and plan.actions.shape == (150, 16) and np.isfinite(plan.final_distance)


def test_a_plan_with_screening_builds_the_screening_simulator_and_is_charged_for_it(monkeypatch):
    """With `screen: true` in the profile the planner screens the first batch on the screening simulator: the
    plan is charged its screening rollouts at optim.screen_rollout_cost, and stays within its budget."""
    from dcubed_ros import config
    from dcubed_ros.optim.planning import PlanRequest, dcubed_config, make_plan

    prof = config.profile("quick")
    optim = {**prof["optim"], "dcubed": {**prof["optim"]["dcubed"], "screen": True}}
    monkeypatch.setattr(config, "profile", lambda name: {**prof, "optim": optim})
    req = PlanRequest("flip", 2, "dcubed", "quick", seed=0, budget=6, arch="cpu", samples=2)
    cfg = dcubed_config(req)
    cost = prof["optim"]["screen_rollout_cost"]
    # K = 2 evaluations of B = 2 leave a first batch of 4: 2 rolled out for real, (4 - 2) / cost screened
    assert cfg.screening() and cfg.screen_cost == cost and cfg.screen_samples == int(2 / cost)
    plan = make_plan(req)
    charged = cfg.screen_samples * cost + 2
    assert plan.history[0]["evaluations"] == pytest.approx(charged)
    assert plan.evaluations == pytest.approx(charged + 2) and charged + 2 <= 6
    assert plan.actions.shape == (150, 16) and np.isfinite(plan.final_distance)  # Flip: fingers only
