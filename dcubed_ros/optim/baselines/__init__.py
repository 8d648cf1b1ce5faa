"""Baselines of the paper in D-Cubed's action contract and API: `Cls(problem, cfg, skills)` and
`run(progress=None, should_stop=None) -> Result`, each within a hard simulator-rollout budget."""
from .diffusion_es import DiffusionES, DiffusionESConfig
from .mppi import MPPI, MPPIConfig
from .skill_mppi import SkillMPPI, SkillMPPIConfig

# name -> (config class, optimiser class, needs the skills)
BASELINES = {
    "mppi": (MPPIConfig, MPPI, False),
    "skill_mppi": (SkillMPPIConfig, SkillMPPI, True),
    "diffusion_es": (DiffusionESConfig, DiffusionES, True),
}
