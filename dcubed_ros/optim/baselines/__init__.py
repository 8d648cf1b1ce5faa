"""Baselines of the paper in D-Cubed's action contract and API: `Cls(problem, cfg, skills)` and
`run(progress=None, should_stop=None) -> Result`, each within a hard simulator-rollout budget. Those with
`differentiable = True` get a DifferentiableProblem (gradients through the simulator)."""
from .diffusion_es import DiffusionES, DiffusionESConfig
from .grad_opt import GradOpt, GradOptConfig
from .hold_still import HoldStill, HoldStillConfig
from .ldm_guidance import LDMGuidance, LDMGuidanceConfig
from .mppi import MPPI, MPPIConfig
from .skill_mppi import SkillMPPI, SkillMPPIConfig

# name -> (config class, optimiser class, needs the skills)
BASELINES = {
    "mppi": (MPPIConfig, MPPI, False),
    "skill_mppi": (SkillMPPIConfig, SkillMPPI, True),
    "diffusion_es": (DiffusionESConfig, DiffusionES, True),
    "ldm_guidance": (LDMGuidanceConfig, LDMGuidance, True),  # needs gradients: a DifferentiableProblem
    "grad_opt": (GradOptConfig, GradOpt, False),  # needs gradients: a DifferentiableProblem
    "hold_still": (HoldStillConfig, HoldStill, False),  # the table's reference: no motion at all
}
