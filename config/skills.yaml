# Skills: the play dataset, the skill VAE and the latent diffusion model (LDM), per profile.
#   quick: small networks that train in minutes on a 2-core CPU (the shipped checkpoints in
#          dcubed_ros/data/checkpoints/quick were made with these settings).
#   paper: the paper's sizes (VAE 4-layer LSTMs of width 256, Adam lr 1e-4; LDM nanoGPT 6 layers,
#          4 heads, embedding 312, batch 256, Adam lr 1e-4); meant for a GPU.
# `common` is overlaid with the profile's own section, as in profiles.yaml.

common:
  skill_horizon: 10            # H: actions per skill latent
  trajectory_steps: 150        # T: env steps of one skill trajectory -> T / H = 15 latents
  action_dim: 22               # one hand: 16 joint deltas + 3 base translation + 3 base rotation
  data:
    # The play dataset is data, as in the paper (recorded once): a shipped file, read by training. It was made
    # by the synthetic generator (dcubed_ros/skills/play_data.py) with the settings below:
    #   dcubed play generate --steps 50000 --seed 0 --episode-steps 1000 --out dcubed_ros/data/play/play.npz
    # Regenerating it on another CPU can differ in the last bits (numpy's SIMD dispatch), hence a file.
    file: play/play.npz          # relative to dcubed_ros/data; `--data` given to training replaces it
    steps: 50000               # about the paper's 20 minutes of play (~50K data points)
    episode_steps: 1000        # the generator writes episodes of this length
    seed: 0
    brisk_fraction: 0.0        # share of brisk episodes (play_data.BRISK: up to the action limit, steady pushes,
                               # the wrist in +-0.25); measured at 0.4 and not shipped (docs/skills.md)
    brisk_style: brisk         # how those episodes move: brisk, reach (the brisk wrist, calm fingers) or command
                               # (controls held at steady values); reach and command at 0.4 of 150,000 steps
                               # measured and not shipped either (docs/skills.md)
    holdout_fraction: 0.1      # the last 10% of episodes are held out of training (for checks and tests)
  vae:
    latent_dim: 16
    kl_weight: 1.0e-3          # beta on KL(q(z|a) || N(0, I)); the reconstruction term is the summed squared
                               # error of the H x 22 chunk (a unit-variance Gaussian NLL up to a factor 2)
    output_scale: 1.0          # s: the decoder outputs s * tanh, clamped to [-1, 1] when decoding, so held full-limit
                               # commands are reachable; 1.2 measured on command play, level on coverage, not
                               # shipped (docs/skills.md)
  ldm:
    diffusion_steps: 200
    cosine_s: 0.008
    max_beta: 0.999
    dropout: 0.0
    skip: true                 # G = sqrt(abar) z_i + sqrt(1 - abar) F: still an x0 prediction (ldm.py)
    loss_weight: snr+1         # x0 loss weighted by 1 / (1 - abar_i); "uniform" is the paper's plain x0 loss
  raw_ldm:                     # the "without skills" ablation (dcubed_ros/skills/raw_diffusion.py): the LDM
                               # over raw actions; every setting not given here is the `ldm` section's (the
                               # same schedule, 200 steps, and network sizes), so the ablation differs in the space
    chunk: 10                  # env steps per token: 15 tokens of 10 x 22 = 220 numbers

quick:
  vae:
    hidden: 96
    layers: 2
  vae_train:
    steps: 3000
    batch_size: 256
    lr: 1.0e-3                 # the paper's 1e-4 needs many more steps than a CPU budget allows
    log_every: 50
    save_every: 500
  ldm:
    n_layer: 4
    n_head: 4
    n_embd: 64
  ldm_train:
    steps: 9000
    batch_size: 128
    lr: 5.0e-4
    weight_decay: 0.0
    log_every: 50
    save_every: 500
  raw_ldm:
    skip: false                # tokens (220) wider than the embedding (64): the skip form cannot denoise the
                               # directions outside the head's range (raw_diffusion.py), so predict x0 directly
    loss_weight: uniform       # ... with the paper's plain x0 loss (SNR+1 weighting belongs to the skip form)
  raw_ldm_train:               # as ldm_train, fewer steps: about 10 minutes on the 2-core CPU
    steps: 6000
    batch_size: 128
    lr: 5.0e-4
    weight_decay: 0.0
    log_every: 50
    save_every: 500

paper:
  vae:
    hidden: 256
    layers: 4
  vae_train:
    steps: 100000
    batch_size: 256
    lr: 1.0e-4
    log_every: 200
    save_every: 5000
  ldm:
    n_layer: 6
    n_head: 4
    n_embd: 312
  ldm_train:
    steps: 100000
    batch_size: 256
    lr: 1.0e-4
    weight_decay: 0.0
    log_every: 200
    save_every: 5000
  raw_ldm_train:
    steps: 100000
    batch_size: 256
    lr: 1.0e-4
    weight_decay: 0.0
    log_every: 200
    save_every: 5000
