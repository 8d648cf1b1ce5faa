"""Skills: the play dataset, the skill VAE and the latent diffusion model (LDM), their training and checkpoints.

    play_data.py    PlayData (the dataset format) and the synthetic play generator
    mcap_import.py  MCAP logs of /leap_hand/joint_states -> PlayData
    vae.py          SkillVAE: H = 10 action chunks <-> skill latents
    ldm.py          LatentDiffusion: nanoGPT-style denoiser over 15 latents; posterior(z_i, i) for samplers
    raw_diffusion.py  the same diffusion over raw actions (15 tokens of 10 x 22), the "without skills"
                    ablation: load_raw_actions(profile) -> RawActions (the interface of Skills)
    checkpoint.py   save/load with config, profile, dataset hash, training state; CheckpointError
    train.py        `dcubed train vae|ldm|raw-ldm` (main(argv), build_parser(), add_arguments(parser))
    pretrained.py   load_skills(profile) -> Skills: the pair the planner uses (prior, posterior, decode);
                    TrajectoryDiffusion, what samplers use of Skills and RawActions alike
    figure.py       docs/skills.png
    settings.py     config/skills.yaml per profile, the shipped checkpoint folder

Nothing is imported here, so `import dcubed_ros.skills` stays cheap; import the modules you need.
"""
