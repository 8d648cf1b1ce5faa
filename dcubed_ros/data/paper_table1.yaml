# The D-Cubed paper's Table 1 (../shared/seed/d-cubed-paper.tex.txt, "tab:main_result"): normalised improvement
# of the EMD (Sinkhorn, p = 1, blur 1e-4), mean and std over 3 seeds, on DexDeform's simulator, goals and
# budget -- not ours. The paper gives its budget as optimisation time (MPPI's 30 x 15 "result in the same
# optimisation time as D-Cubed"), not in rollouts. Grad TrajOpt and PPO are DexDeform's figures.
# Keys are our method names where we have the method (PPO we do not). The figures are as printed: PPO's and the
# guided LDM's last three columns are the same, as are Grad TrajOpt's first and second three.
source: "D-Cubed (Yamada et al.), Table 1"
tasks: [folding, rope, bun, dumpling, wrap, flip]
methods:
  grad_opt:     [[0.032, 0.061], [0.079, 0.026], [0.000, 0.000], [0.032, 0.061], [0.079, 0.026], [0.000, 0.000]]
  mppi:         [[0.002, 0.005], [0.000, 0.000], [0.000, 0.000], [0.021, 0.042], [0.000, 0.000], [0.000, 0.000]]
  skill_mppi:   [[0.020, 0.002], [0.000, 0.000], [0.048, 0.012], [0.052, 0.034], [0.000, 0.000], [0.000, 0.000]]
  ppo:          [[0.361, 0.173], [0.460, 0.257], [0.069, 0.117], [0.009, 0.014], [0.016, 0.016], [0.448, 0.080]]
  ldm_guidance: [[0.050, 0.038], [0.001, 0.001], [0.019, 0.018], [0.009, 0.014], [0.016, 0.016], [0.448, 0.080]]
  diffusion_es: [[0.403, 0.227], [0.192, 0.059], [0.273, 0.092], [0.179, 0.057], [0.305, 0.007], [0.678, 0.032]]
  dcubed:       [[0.871, 0.021], [0.741, 0.031], [0.704, 0.012], [0.699, 0.037], [0.512, 0.032], [0.909, 0.025]]
