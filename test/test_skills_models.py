"""Skill VAE and latent diffusion model: the shipped quick checkpoints do their jobs on held-out play data.

Tolerances (stated here, and in the report):
* VAE: held-out chunk reconstruction MSE < 0.25 x the MSE of predicting the mean chunk.
* LDM denoiser on held-out trajectories at i = 30 (noise std 0.25 in units of the latents' spread): x0 error
  (MSE) < 0.4 x the noise variance (the noisy input itself is 1.07 x off). Much below that is out of
  reach at any step: the latent means carry detail at about the VAE's posterior std (~0.05), below
  which nothing can be denoised, and the decoder ignores it anyway.
* Unguided samples decoded to actions (128 trajectories): per action dimension |mean - play mean| < 0.1
  (the per-trajectory means of play windows spread by ~0.17) and std within [0.5, 1.5] x the play
  data's (median over dimensions within [0.75, 1.25]); step-to-step action change within 2x the play
  data's. The quick model's samples are narrower than the data mostly in the base translation
  (std ratio ~0.6 there, 0.8-0.9 for the fingers).
"""
import numpy as np
import pytest
import torch

from dcubed_ros.skills import checkpoint as ckpt
from dcubed_ros.skills.ldm import LatentDiffusion, LDMConfig, cosine_betas
from dcubed_ros.skills.pretrained import load_skills
from dcubed_ros.skills.settings import shipped_dir
from dcubed_ros.skills.train import trajectory_latents


@pytest.fixture(scope="module")
def skills():
    torch.set_num_threads(1)
    return load_skills("quick")


def test_shipped_checkpoints_match_the_training_data(skills, play):
    data = ckpt.load(shipped_dir("quick") / "vae.pt", "vae", profile="quick")
    assert data["dataset"]["hash"] == play[0].hash()
    assert (shipped_dir("quick") / "ldm.pt").stat().st_size < 5e6
    assert (shipped_dir("quick") / "vae.pt").stat().st_size < 5e6


def test_vae_reconstructs_held_out_chunks(skills, play):
    held = torch.from_numpy(play[2].windows(10, stride=10))
    with torch.no_grad():
        recon, _, _ = skills.vae(held, sample=False)
    err = ((recon - held) ** 2).mean().item()
    mean_chunk = ((held - held.mean(0, keepdim=True)) ** 2).mean().item()
    assert err < 0.25 * mean_chunk, (err, mean_chunk)


def test_decoded_actions_stay_in_bounds(skills):
    g = torch.Generator().manual_seed(0)
    z = torch.randn(64, 15, skills.latent_dim, generator=g) * 10  # far outside the data
    a = skills.decode(z)
    assert a.shape == (64, 150, 22)
    assert a.abs().max() <= 1.0


def test_a_scaled_decoder_reaches_the_action_limit_and_still_learns_past_it():
    """output_scale s > 1: decoded actions reach exactly +-1 at a finite pre-activation and never leave [-1, 1];
    training fits the unclamped s * tanh, so an output beyond the limit is still pulled back to a target inside."""
    from dcubed_ros.skills.vae import SkillVAE, VAEConfig

    torch.manual_seed(0)
    vae = SkillVAE(VAEConfig(hidden=16, layers=1, output_scale=1.2))
    with torch.no_grad():
        vae.dec_out.weight.zero_()
        vae.dec_out.bias.fill_(2.0)  # tanh(2) = 0.964: s * tanh = 1.157, past the limit
    a = vae.decode(torch.zeros(3, 16))
    assert torch.equal(a, torch.ones_like(a))  # clamped to the limit exactly
    target = torch.full((3, 10, 22), 0.5)
    vae.loss(target)["loss"].backward()
    assert (vae.dec_out.bias.grad > 0).all()  # a clamp would give no gradient here


def test_denoiser_recovers_held_out_latents_at_small_noise(skills, play):
    z0, _ = trajectory_latents(skills.vae, play[2], 15, stride=10)
    z0 = skills.ldm.normalise(z0)
    g = torch.Generator().manual_seed(1)
    i = 30
    noise_var = (1 - skills.ldm.alphas_cumprod[i]).item()
    zi = skills.ldm.q_sample(z0, i, torch.randn(z0.shape, generator=g))
    with torch.no_grad():
        x0 = skills.ldm.predict_x0(zi, i)
    err = ((x0 - z0) ** 2).mean().item()
    naive = ((zi / skills.ldm.sqrt_abar[i] - z0) ** 2).mean().item()
    assert naive > 0.95 * noise_var
    assert err < 0.4 * noise_var, (err, noise_var, naive)


def test_samples_look_like_play_data(skills, play):
    g = torch.Generator().manual_seed(2)
    a = skills.decode(skills.sample(128, generator=g)).numpy().reshape(-1, 22)
    ref = play[0].actions
    assert np.all(np.abs(a.mean(0) - ref.mean(0)) < 0.1), np.abs(a.mean(0) - ref.mean(0)).round(3)
    ratio = a.std(0) / ref.std(0)
    assert np.all((ratio > 0.5) & (ratio < 1.5)), ratio.round(2)
    assert 0.75 < np.median(ratio) < 1.25
    steps = np.abs(np.diff(a.reshape(128, 150, 22), axis=1)).mean()
    assert steps < 2 * np.abs(np.diff(ref, axis=0)).mean()


def test_the_ldm_moves_the_wrist_about_as_far_as_the_play_data(skills, play):
    """What the planners draw from: the LDM's samples move the wrist at the held-out play windows' speed (within
    25%) and over at least 0.6 of their net travel (p90), and their latents are not shrunk below 0.7 of the
    play's RMS (`skills.fidelity`; the shipped skills: 0.97, 0.81 and 0.81 of the play's)."""
    from dcubed_ros.skills.fidelity import fidelity

    f = fidelity(skills, play[0], samples=128)
    p, ldm = f["play"], f["ldm"]
    assert abs(ldm["wrist_abs"] / p["wrist_abs"] - 1) < 0.25, f
    assert ldm["travel_p90"] > 0.6 * p["travel_p90"], f
    assert ldm["latent_rms"] > 0.7 * p["latent_rms"], f
    assert abs(f["reconstruction"]["travel_p90"] / p["travel_p90"] - 1) < 0.25, f


def test_posterior_is_the_papers_equations():
    ldm = LatentDiffusion(LDMConfig(latent_dim=3, n_tokens=15, n_layer=1, n_head=1, n_embd=8))
    b = cosine_betas(200).numpy()
    # the schedule's published numbers (N = 200, s = 0.008; only the last beta is clipped)
    assert b[0] == pytest.approx(2.55e-4, rel=0.01) and b[199] == pytest.approx(0.999)
    assert ldm.alphas_cumprod[199].item() == pytest.approx(6.07e-8, rel=0.02)
    assert ldm.posterior_variance[1].sqrt().item() == pytest.approx(0.0123, rel=0.01)
    assert ldm.posterior_variance[100].sqrt().item() == pytest.approx(0.125, rel=0.01)
    z0 = torch.randn(4, 15, 3)
    ldm.predict_x0 = lambda z, i, clip=None: z0  # a perfect denoiser
    for i in (0, 1, 57, 199):
        zi = torch.randn(4, 15, 3)
        mean, var, x0 = ldm.posterior(zi, i)
        ab, abp, be = (ldm.alphas_cumprod[i].double(), ldm.alphas_cumprod_prev[i].double(), ldm.betas[i].double())
        want = (abp.sqrt() * be / (1 - ab)) * z0 + ((1 - be).sqrt() * (1 - abp) / (1 - ab)) * zi
        torch.testing.assert_close(mean.double(), want.double(), atol=1e-4, rtol=1e-3)  # float32 buffers
        assert var.shape == (4, 1, 1)
        assert var[0, 0, 0].item() == pytest.approx(((1 - abp) / (1 - ab) * be).item(), abs=1e-7)
    # noise-free input: the mean is sqrt(abar_{i-1}) z0, and the last step returns z0 itself
    mean, var, _ = ldm.posterior(ldm.alphas_cumprod[80].sqrt() * z0, 80)
    torch.testing.assert_close(mean, ldm.alphas_cumprod_prev[80].sqrt() * z0, atol=1e-5, rtol=1e-4)
    mean, var, _ = ldm.posterior(torch.randn(4, 15, 3), 0)
    torch.testing.assert_close(mean, z0, atol=1e-5, rtol=1e-5)
    assert var.max().item() == 0.0
    with pytest.raises(ValueError, match="out of range"):
        ldm.posterior(z0, 200)


def test_denoiser_is_non_causal():
    torch.manual_seed(0)
    ldm = LatentDiffusion(LDMConfig(latent_dim=4, n_tokens=15, n_layer=2, n_head=2, n_embd=16)).eval()
    assert ldm.cfg.skip  # G = sqrt(abar) z_i + sqrt(1 - abar) F: the prediction is still of z_0
    z = torch.randn(1, 15, 4)
    z2 = z.clone()
    z2[0, -1] += 1.0  # change only the last latent: the first output must change too
    with torch.no_grad():
        y, y2 = ldm.predict_x0(z, 5), ldm.predict_x0(z2, 5)
    assert (y[0, 0] - y2[0, 0]).abs().max() > 1e-6
