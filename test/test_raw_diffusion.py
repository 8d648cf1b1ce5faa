"""The diffusion model over raw actions (the "without skills" ablation): the shipped quick checkpoint loads,
is trained, and D-Cubed runs over it unchanged.

Tolerances (stated here, and in the report):
* Held-out denoising (430 held-out play trajectories, the same fixed steps and noise for both models): x0
  MSE over uniformly drawn steps < 0.5 x that of the untrained network (which predicts about the mean,
  MSE ~1 in normalised units); at i = 30 the x0 error is below the noise variance (the noisy input itself).
* Unguided samples decoded to actions (128 trajectories): per action dimension |mean - play mean| < 0.5 x
  the play data's std, std within [0.4, 1.6] x the play data's; the mean step-to-step action change within
  [0.5, 2] x the play data's. An untrained network fails the std test (its samples sit at the mean) and a
  network that leaves noise in the samples fails the step-change test (white noise changes ~50x as much).
"""
import numpy as np
import pytest
import torch

from dcubed_ros.optim.dcubed import DCubed, DCubedConfig
from dcubed_ros.optim.latents import latents_to_actions
from dcubed_ros.optim.problem import Problem
from dcubed_ros.skills import checkpoint as ckpt
from dcubed_ros.skills.play_data import generate
from dcubed_ros.skills.pretrained import load_skills
from dcubed_ros.skills.raw_diffusion import (RawActions, build_raw_ldm, load_raw_actions, set_action_stats,
                                             to_tokens)
from dcubed_ros.skills.settings import shipped_dir, skills_profile
from dcubed_ros.skills.train import build_parser, main


@pytest.fixture(scope="module")
def raw():
    torch.set_num_threads(1)
    return load_raw_actions("quick")


def test_shipped_model_loads_with_the_skill_ldms_schedule(raw, play):
    assert isinstance(raw, RawActions)
    assert (raw.n_latents, raw.latent_dim, raw.chunk, raw.horizon) == (15, 220, 10, 150)
    assert raw.n_steps == 200 and str(raw.device) == "cpu"
    skills = load_skills("quick")
    torch.testing.assert_close(raw.ldm.alphas_cumprod, skills.ldm.alphas_cumprod)  # the same diffusion
    data = ckpt.load(shipped_dir("quick") / "raw_ldm.pt", "raw_ldm", profile="quick")
    assert data["dataset"]["hash"] == play[0].hash() and data["chunk"] == 10 and data["action_dim"] == 22
    assert (shipped_dir("quick") / "raw_ldm.pt").stat().st_size < 5e6
    # normalised per action dimension with the training data's statistics, repeated over a token's 10 steps
    mean = torch.from_numpy(play[1].actions.astype(np.float64).mean(0)).float()
    torch.testing.assert_close(raw.ldm.latent_mean, mean.repeat(10), atol=1e-5, rtol=1e-4)


def test_decode_gives_bounded_actions_and_inverts_encode(raw, play):
    g = torch.Generator().manual_seed(0)
    a = raw.decode(raw.prior(4, generator=g) * 10)  # far outside the data
    assert a.shape == (4, 150, 22) and a.abs().max() <= 1.0
    held = torch.from_numpy(play[2].windows(150, stride=150)[:8])
    z = raw.encode(held)
    assert z.shape == (8, 15, 220)
    torch.testing.assert_close(raw.decode(z), held, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(z[:, 1, :22], raw.ldm.normalise(to_tokens(held, 10))[:, 1, :22])
    torch.testing.assert_close(z[:, 1, 22:44], ((held[:, 11] - held.new_tensor(play[1].actions.mean(0)))
                                                 / held.new_tensor(play[1].actions.std(0))), atol=1e-3, rtol=1e-3)
    # a two-hand task with moving bases: one trajectory per hand, 2 x 22 actions per step (hand 0's first)
    both = latents_to_actions(raw, torch.stack([z[:4], z[4:]], dim=1), fixed_base=False)
    assert both.shape == (4, 150, 44)
    np.testing.assert_allclose(both[:, :, :22], held[:4].numpy(), atol=1e-5)
    np.testing.assert_allclose(both[:, :, 22:], held[4:].numpy(), atol=1e-5)


def _x0_mse(ldm, z0, i, noise):
    with torch.no_grad():
        return ((ldm.predict_x0(ldm.q_sample(z0, i, noise), i) - z0) ** 2).mean().item()


def test_denoising_is_far_better_than_the_untrained_networks(raw, play):
    z0 = raw.encode(torch.from_numpy(play[2].windows(150, stride=10)))
    g = torch.Generator().manual_seed(1)
    i = torch.randint(0, raw.n_steps, (len(z0),), generator=g)
    noise = torch.randn(z0.shape, generator=g)
    torch.manual_seed(0)
    untrained = build_raw_ldm(skills_profile("quick")).eval()
    set_action_stats(untrained, raw.ldm.latent_mean[:22], raw.ldm.latent_std[:22])
    trained_err, untrained_err = _x0_mse(raw.ldm, z0, i, noise), _x0_mse(untrained, z0, i, noise)
    assert trained_err < 0.5 * untrained_err, (trained_err, untrained_err)
    noise_var = (1 - raw.ldm.alphas_cumprod[30]).item()
    assert _x0_mse(raw.ldm, z0, 30, noise) < noise_var


def test_samples_look_like_play_data(raw, play):
    a = raw.decode(raw.sample(128, generator=torch.Generator().manual_seed(2))).numpy()
    assert a.shape == (128, 150, 22) and np.abs(a).max() <= 1.0
    ref = play[1].actions
    flat = a.reshape(-1, 22)
    off = np.abs(flat.mean(0) - ref.mean(0)) / ref.std(0)
    assert np.all(off < 0.5), off.round(2)
    ratio = flat.std(0) / ref.std(0)
    assert np.all((ratio > 0.4) & (ratio < 1.6)), ratio.round(2)
    change = np.abs(np.diff(a, axis=1)).mean() / np.abs(np.diff(ref, axis=0)).mean()
    assert 0.5 < change < 2.0, change


def test_dcubed_runs_over_raw_actions():
    raw = load_raw_actions("quick")
    prob, mean_prob = Problem("flip", 2, "quick", n_envs=2, arch="cpu"), Problem("flip", 2, "quick", 1, arch="cpu")
    try:
        seen = []
        res = DCubed(raw, prob, mean_prob, DCubedConfig(samples=2, eval_steps=2, seed=1)).run(progress=seen.append)
        assert res.actions.shape == (150, 16) and np.abs(res.actions).max() <= 1.0  # flip: fixed base, 16 joints
        assert res.evaluations == 2 * (2 + 1) - 1 == seen[-1].evaluations  # no mean rolled out at step 0
        assert np.isfinite(res.cost) and res.cost <= min(np.nanmin([r.batch_best, r.current_cost]) for r in seen)
        # scored in the batch of B, decoded there with batch-size-dependent kernels: equal to float noise
        assert mean_prob.evaluate(res.actions[None])[0] == pytest.approx(res.cost, rel=1e-4)
    finally:
        prob.close()
        mean_prob.close()


def test_missing_checkpoint_says_how_to_train(tmp_path):
    with pytest.raises(ckpt.CheckpointError,
                       match=r"raw_ldm\.pt does not exist.*dcubed train raw-ldm --profile paper"):
        load_raw_actions("paper", tmp_path)
    with pytest.raises(ckpt.CheckpointError, match=r"raw_ldm\.pt was trained with profile 'quick'.*'paper'"):
        load_raw_actions("paper", shipped_dir("quick"))


def test_command_trains_resumes_and_loads(tmp_path, capsys):
    torch.set_num_threads(1)
    assert build_parser().parse_args(["raw-ldm"]).model == "raw-ldm"
    data = generate(3000, seed=7, episode_steps=500).save(tmp_path / "play.npz")
    out = tmp_path / "run"
    common = ["--profile", "quick", "--out", str(out), "--data", str(data), "--device", "cpu"]
    assert main(["raw-ldm", *common, "--steps", "2"]) == 0
    assert main(["raw-ldm", *common, "--steps", "3", "--resume"]) == 0
    saved = ckpt.load(out / "raw_ldm.pt", "raw_ldm", profile="quick")
    assert saved["step"] == 3 and saved["dataset"]["steps"] == 3000 and saved["optimizer"]
    assert not saved["model_config"]["skip"] and saved["model_config"]["diffusion_steps"] == 200
    assert (out / "raw_ldm_loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    raw = load_raw_actions("quick", out)
    assert raw.decode(raw.sample(2)).shape == (2, 150, 22)
    assert main(["raw-ldm", *common, "--steps", "3", "--resume"]) == 0
    assert "already trained" in capsys.readouterr().out


def test_skip_form_needs_an_embedding_as_wide_as_a_token():
    cfg = skills_profile("quick")
    cfg["raw_ldm"]["skip"] = True  # 220-number tokens, embedding 64: the skip would leave noise in the samples
    with pytest.raises(ValueError, match="skip: true needs an embedding at least as wide as a token"):
        build_raw_ldm(cfg)
    paper = build_raw_ldm(skills_profile("paper"))  # embedding 312: the skill LDM's skip form, unchanged
    assert paper.cfg.skip and paper.cfg.loss_weight == "snr+1" and paper.cfg.latent_dim == 220
