# Simulation and optimisation profiles. Every command takes --profile.
#   quick: CPU-sized (small grid, few particles, coarser time step): a whole optimisation in minutes on 2 cores.
#   paper: the paper's and DexDeform's settings (64^3 grid, dt 5e-5, 40 substeps per env step, 10k particles).
# One env step is 2 ms of simulated time in both, so an action sequence means the same motion in either.

common:
  sim:
    env_step_s: 2.0e-3         # simulated time of one env step (dt x substeps), whatever the substeps
    gravity_scale: 30.0        # DexDeform and PlasticineLab multiply the configured gravity by 30
    ground_friction: 500.0     # >= 99 means a sticky floor, as in every DexDeform task
    softness: 666.0            # contact softness of the hand primitives (DexDeform)
    particle_volume: 6.1035e-5 # (1/64/2)^2 as DexDeform; density 1 (mass = volume)
    min_singular_value: 0.05   # singular values of F are clamped here before the return mapping
    # Grid nodes this close to a hand primitive (in cells) count as touching it. 0 is DexDeform's contact, which
    # lets ~1% of the dough lag inside a finger pushed in at full speed.
    contact_margin_cells: 0.3
  cost:
    metric_blur: 1.0e-4        # the paper's Sinkhorn (p = 1) blur, over all particles
    in_loop_blur: 1.0e-2       # optimisers score candidates with a coarser blur ...
    in_loop_points: 512        # ... on this many fixed particles and goal points (gap: bench/bench_cost.py)
  action:
    # Scale of a unit action per env step (DexDeform's JointVel_Fk: 0.33 * 0.002 rad per substep * 40).
    joint_delta_rad: 0.0264
    base_translation: 0.01     # sim units per env step
    base_rotation_rad: 0.015   # per env step, axis-angle, applied in the world frame about the wrist

quick:
  optim:
    # Budgets are simulator compute in plain rollouts. A rollout through the differentiable simulator (forward with
    # checkpoints + backward) is charged this many (grad_opt, ldm_guidance, dcubed_grad). Measured by
    # `bench/bench_gradients.py --task folding --batches 1,4` (2026-12-17, 2 cores): (forward + backward) /
    # batched forward = 5.7 at B = 1, 9.2 at B = 4; the lower one, rounded up, is charged.
    gradient_rollout_cost: 6.0
    # A rollout on the screening simulator (screen_sim below) is charged this many plain ones (dcubed screen).
    # Measured by `bench/bench_screen.py` (2026-12-21, one thread, B = 21): screening / quick wall time 0.21 to
    # 0.27 over the six tasks, and up to 0.335 in runs beside other jobs; the highest, rounded up, is charged.
    screen_rollout_cost: 0.35
    dcubed:
      samples: 8               # B candidates per evaluation
      eval_steps: 10           # K of the LDM's 200 reverse steps roll out and select: 10 x 8 + 8 means = 88 rollouts
      default_budget: 90       # without --budget: the baselines' 90 (three rounds of 30, run_budget below)
      start: samples           # first B clean LDM samples, the best re-noised to restart_step (a deviation, measured:
      restart_step: 100        #   docs/eval/README.md); `start: noise` is the paper's (10 x 9 - 1 = 89 rollouts)
      fill_budget: true        # what K whole evaluations leave of a --budget goes to the first batch (30: 13 + 8 + 1
                               #   + 8 where it spent 25), so D-Cubed spends the rollouts the baselines spend
      screen: true             # the first batch screened on screen_sim, its 2 best rolled out (a deviation, measured
                               #   on all 36 cells: at 30 +0.029 [-0.002, +0.061] a run, IQM 0.284 -> 0.311; at 90
                               #   +0.035 [-0.012, +0.082], IQM 0.399 -> 0.442, Bun 0.214 -> 0.334; docs/eval/README.md,
                               #   fourteenth and fifteenth parts). The gradient-free baselines have the option too
      screen_every: true       # every later evaluation screened too: 17 candidates for the charge of 8 (2 rolled out for
                               #   real, 17 x 0.35 screened), the 2 best rolled out for real (a deviation, measured on
                               #   all 36 cells: at 30 +0.019 [+0.002, +0.036] a run, IQM 0.311 -> 0.357; at 90
                               #   +0.036 [+0.014, +0.062], IQM 0.442 -> 0.493; docs/eval/README.md, sixteenth part)
      coupled_hands: 0.5       # two-hand tasks: half of every batch drives both hands by one mirrored skill trajectory
                               #   (a deviation, measured at 30: Bun 0.015 -> 0.043, +0.027 [+0.005, +0.055]; Rope 0.203
                               #   -> 0.330, Dumpling 0.167 -> 0.137, both within their CIs; docs/eval/README.md, twelfth
                               #   part). Every method has the option; skill-MPPI measured worse with it,
                               #   Diffusion-ES and MPPI better
      run_budget: 30           # a budget of 60 or more runs in rounds of 30 (90: three), each with a fresh first batch,
                               #   refining the best of all rounds so far (a deviation, measured at 90 on all six tasks:
                               #   +0.028 [+0.002, +0.055] a run, Bun +0.084; docs/eval/README.md, eighth part).
                               #   fresh_rounds: false (later rounds only refine) measured worse on Dumpling (tenth part)
      second_ldm: ldm_command.pt  # a second LDM over the same VAE, trained on command play (held, vigorous commands;
                               #   checkpoints/quick/COMMANDS.md): in every round of a budget in rounds (60 and more)
      first_second_ldm: 10     #   10 of the 31 screened first-batch candidates are its samples, and the round's
      follow_best_prior: true  #   refinement is carried by the LDM that drew the best so far (a deviation, measured at
      second_ldm_in_rounds: true  # 90 on all 36 cells: Rope +0.124, the others level; at 30 it lost Rope 0.289 ->
                               #   0.250, so one round draws from the LDM alone: docs/eval/README.md, 22nd part)
                               # later_samples: 5 (the evaluations after the first of 8 screened candidates, not 17:
                               #   four evaluations at 30, not three, of the same first batch) measured at 30 on all
                               #   36 cells with the first batch held: -0.029 [-0.058, -0.004] a run (Dumpling -0.077,
                               #   Folding -0.034); the profile's split stays (docs/eval/README.md, 25th part)
    # baselines get D-Cubed's budget (rollouts); each spends it in whole batches of `samples`
    mppi:
      samples: 30              # the paper's MPPI: 30 samples, a 15-step window receding over the 150 steps
      horizon: 15
      noise_sigma: 0.5
      temperature: 0.1         # relative to the batch's cost spread
      budget: 90               # 3 iterations
      coupled_hands: 0.5       # measured better with it at 30 (Bun 0.020 -> 0.043; Rope, Dumpling within -0.005;
                               #   docs/eval/README.md)
    skill_mppi:
      samples: 30              # over skill latents: horizon 15 skills = the whole task
      horizon: 15
      noise_sigma: 1.0         # normalised latent units
      temperature: 0.1
      budget: 90
                               # screen: true (D-Cubed's screened first batch, baselines/base.py) measured on all 36
                               #   cells: at 30 +0.015 [-0.001, +0.033], at 90 -0.021 [-0.051, +0.008] (lower on 23
                               #   of 36), pooled -0.003; off, its better setting at the planner's default of 90
                               #   (docs/eval/README.md, fifteenth to seventeenth parts)
    diffusion_es:
      samples: 10              # population; 1 initial + 8 generations
      init_steps: 20
      max_truncation: 10       # of the LDM's 200 steps (the original's 5 of 100), down to 1
      min_truncation: 1
      temperature: 0.1
      budget: 90
      coupled_hands: 0.5       # measured better with it at 30 (Bun 0.014 -> 0.074, Rope 0.134 -> 0.190, Dumpling
                               #   0.162 -> 0.180; docs/eval/README.md)
                               # run_budget: 30 (rounds, baselines/rounds.py) measured at 90: +0.024 [-0.037, +0.105]
                               #   over 34 cells, all of it Flip's; not adopted (docs/eval/README.md, tenth part)
                               # screen: true (D-Cubed's screened first batch) measured at 30 on all 36 cells:
                               #   -0.047 [-0.115, +0.011]; not adopted (docs/eval/README.md, fifteenth part)
                               # first_second_ldm: 3 (a third of the population from D-Cubed's command LDM,
                               #   second_ldm: ldm_command.pt) measured at 90 on all 36 cells: -0.045 [-0.100, -0.006]
                               #   (Flip -0.191, Bun +0.025); not adopted (twenty-third and twenty-fourth parts)
    dcubed_raw:                # ablation: the same sampler over a diffusion model of raw actions (no skills)
      samples: 8
      eval_steps: 10
      start: samples
      restart_step: 100
      fill_budget: true
    dcubed_strided:            # ablation: the old sampler, K Gaussian jumps between K of the 200 steps
      samples: 8
      eval_steps: 10
      schedule: strided
    dcubed_grad:               # ablation: D-Cubed plus gradient guidance of the sample centre (second half)
      samples: 8
      eval_steps: 10
      start: samples
      restart_step: 100
      fill_budget: true
      guidance_scale: 1.0e-4
      guide_fraction: 0.5
    ldm_guidance:              # the skill LDM with classifier guidance through the differentiable simulator
      samples: 0               # 0: as many as the budget allows (B x (guided steps + 1) rollouts)
      reverse_steps: 10
      guidance_scale: 1.0e-4   # the paper's gamma, in the second half of the reverse process
      guide_fraction: 0.5
      budget: 90
    grad_opt:                  # Adam on the actions through the differentiable simulator (PlasticineLab)
      samples: 1
      lr: 0.1
      init_scale: 1.0e-4
      budget: 90               # one forward + backward pass counts gradient_rollout_cost rollouts
  sim:
    n_grid: 48                 # fingers (radius 0.022 at hand scale 2) stay ~2 cells thick
    bound: 3                   # wall thickness in grid cells (slip walls, sticky floor); floor at 3/48
    # Substeps sized by the material (sim/simulator.py substeps_and_dt): the fewest per env step with the elastic
    # wave crossing at most `courant` of a cell per substep: 13 for E = 4000, 41 for E = 40000
    courant: 0.5
    # The hand's soft contact blends a node's velocity toward the hand's once per substep; it keeps the grip it
    # had per substep of this length (the quick profile's dt before substeps were sized by the material)
    contact_dt: 1.0e-4
    particles: 2000            # per 10k-particle object of the paper profile (tasks scale by this)
  # The screening simulator: the same scenes on a coarser grid with fewer particles (the same floor height, 2/32 =
  # 3/48, and particles per cell), a first look at many candidates for a fraction of a rollout (dcubed screen:
  # true). Its costs rank LDM samples as the quick simulator's do (Spearman 0.81-0.98 on Folding, Rope, Bun and
  # Dumpling) and put the quick simulator's best of 16 first or second on 16 of the 18 goals (bench/bench_screen.py,
  # docs/sim.md).
  screen_sim:
    n_grid: 32
    bound: 2
    particles: 600

paper:
  optim:
    # The quick profile's figure: not yet measured at this size (`bench/bench_gradients.py --profile paper`
    # measures it; on a GPU the ratio differs again).
    gradient_rollout_cost: 6.0
    dcubed:
      samples: 16
      eval_steps: 50           # 50 x 17 - 1 = 849 rollouts (the paper's every step: eval_steps: 200)
    mppi:
      samples: 30
      horizon: 15
      noise_sigma: 0.5
      temperature: 0.1
      budget: 840              # 28 iterations (D-Cubed's 850, in whole batches)
    skill_mppi:
      samples: 30
      horizon: 15
      noise_sigma: 1.0
      temperature: 0.1
      budget: 840
    diffusion_es:
      samples: 17              # 1 initial + 49 generations = 850 rollouts
      init_steps: 200
      max_truncation: 10
      min_truncation: 1
      temperature: 0.1
      budget: 850
    dcubed_raw:                # ablation: the same sampler over a diffusion model of raw actions (no skills)
      samples: 16
      eval_steps: 50
    dcubed_strided:            # ablation: the old sampler, K Gaussian jumps between K of the 200 steps
      samples: 16
      eval_steps: 50
      schedule: strided
    dcubed_grad:               # ablation: D-Cubed plus gradient guidance of the sample centre (second half)
      samples: 16
      eval_steps: 50
      guidance_scale: 1.0e-4
      guide_fraction: 0.5
    ldm_guidance:              # the skill LDM with classifier guidance through the differentiable simulator
      samples: 0               # 0: as many as the budget allows (B x (guided steps + 1) rollouts)
      reverse_steps: 50
      guidance_scale: 1.0e-4   # the paper's gamma, in the second half of the reverse process
      guide_fraction: 0.5
      budget: 850
    grad_opt:                  # Adam on the actions through the differentiable simulator (PlasticineLab)
      samples: 1
      lr: 0.1
      init_scale: 1.0e-4
      budget: 850              # one forward + backward pass counts gradient_rollout_cost rollouts
  sim:
    n_grid: 64
    bound: 3                   # as DexDeform: floor at 3/64
    dt: 5.0e-5
    substeps: 40
    particles: 10000
