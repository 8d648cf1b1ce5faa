"""A task problem as optimisers see it: reset to the initial state, roll out B action sequences, get costs.

    prob = Problem("folding", goal_index=0, profile="quick", n_envs=8)
    costs = prob.evaluate(actions)        # (B, T, A) -> in-loop costs (B,), from the initial state
    prob.evaluate(actions[:1])            # fewer candidates than n_envs: only those are simulated
    prob.improvement(final_particles)     # the paper's normalised improvement of final states
    coarse = Problem("folding", 0, "quick", n_envs=36, screen=True)   # the same goal, the screening simulator

    dprob = DifferentiableProblem("folding", 0, "quick", n_envs=1)
    costs = dprob.costs(actions_tensor)   # torch (B,), differentiable in the actions (gradient baselines)
"""
from __future__ import annotations

import numpy as np

from ..sim import goals as goal_store
from ..sim.tasks import build_scene, get_task, make_simulator
from .cost import ShapeCost, check_cloud, normalised_improvement


class Problem:
    def __init__(self, task: str, goal_index: int = 0, profile: str = "quick", n_envs: int = 1,
                 arch: str | None = None, goal: np.ndarray | None = None, base: str = "free", screen: bool = False):
        """`screen`: roll out on the profile's screening simulator (coarser grid, fewer particles: profiles.yaml
        screen_sim), scored against the same goal cloud -- a cheap first look at many candidates."""
        self.spec = get_task(task, base)
        self.task, self.goal_index, self.profile, self.screen = task, goal_index, profile, screen
        self.goal = check_cloud(goal if goal is not None else goal_store.load_goal(task, goal_index, profile))
        self.sim = make_simulator(task, profile, n_envs=n_envs, arch=arch, base=base, screen=screen)
        self.initial_state = self.sim.get_state()
        self.cost = ShapeCost(self.goal, self.sim.N, profile)
        self.horizon, self.action_dim, self.n_envs = self.spec.horizon, self.sim.action_dim, n_envs
        self.evaluations = 0  # simulator rollouts so far (one per candidate)
        self._d0 = None

    @property
    def d0(self) -> float:
        """Metric distance of the initial state to the goal (computed once)."""
        if self._d0 is None:
            self._d0 = float(self.cost.metric(self.initial_state["x"][0]))
        return self._d0

    @property
    def d0_in_loop(self) -> float:
        """In-loop cost of the initial state (for progress estimates; cheap)."""
        if getattr(self, "_d0_loop", None) is None:
            self._d0_loop = float(self.cost.in_loop(self.initial_state["x"][:1])[0])
        return self._d0_loop

    def rollout(self, actions) -> np.ndarray:
        """Final particles (B, N, 3) of B action sequences (B, T, A), each from the initial state; B may be fewer
        than n_envs (the simulator then steps, and is charged for, those alone)."""
        actions = np.asarray(actions)
        if not 1 <= actions.shape[0] <= self.n_envs:
            raise ValueError(f"this problem simulates 1 to {self.n_envs} candidates at once, got {actions.shape[0]}")
        self.sim.set_state(self.initial_state)
        final = self.sim.rollout(actions)
        self.evaluations += len(actions)
        return final

    def evaluate(self, actions) -> np.ndarray:
        """In-loop costs (B,) of B action sequences: lower is better."""
        return self.cost.in_loop(self.rollout(actions))

    def metric(self, particles) -> np.ndarray:
        return self.cost.metric(particles)

    def improvement(self, particles) -> np.ndarray:
        """Normalised improvement max(0, (d0 - dT) / d0) of final particles (N, 3) or (B, N, 3)."""
        return normalised_improvement(self.d0, self.metric(particles))

    def close(self):
        self.sim.close()


class DifferentiableProblem:
    """The same task problem with gradients: in-loop costs as a torch function of the actions, through the
    differentiable simulator. One call of `costs` is B rollouts (a forward pass, and a backward pass when the
    caller differentiates); the counted evaluations are what a budget is charged.

    `lane_goals` puts several runs of one task into one batched simulation: lane l is n_envs candidates scored
    against goal lane_goals[l], each lane's costs computed on their own (as if it were a problem by itself),
    so independent optimisations can share the simulator's batch (GradOpt.run_lanes)."""

    def __init__(self, task: str, goal_index: int = 0, profile: str = "quick", n_envs: int = 1,
                 arch: str | None = None, goal: np.ndarray | None = None, lane_goals: list[int] | None = None,
                 base: str = "free"):
        from ..sim.differentiable import make_differentiable_simulator

        self.spec = get_task(task, base)
        self.task, self.goal_index, self.profile = task, goal_index, profile
        if lane_goals is None:
            goals = [check_cloud(goal if goal is not None else goal_store.load_goal(task, goal_index, profile))]
        else:
            goals = [check_cloud(goal_store.load_goal(task, int(g), profile)) for g in lane_goals]
        self.goal, self.lanes = goals[0], len(goals)
        self.lane_goals = [goal_index] if lane_goals is None else [int(g) for g in lane_goals]
        self.sim = make_differentiable_simulator(task, profile, n_envs=n_envs * self.lanes, arch=arch, base=base)
        self.lane_costs = [ShapeCost(g, self.sim.N, profile) for g in goals]
        self.cost = self.lane_costs[0]
        self.horizon, self.action_dim, self.n_envs = self.spec.horizon, self.sim.action_dim, n_envs  # per lane
        self.evaluations = 0
        start = build_scene(self.spec, profile).particles
        self.lane_d0_in_loop = [float(c.in_loop(start)[0]) for c in self.lane_costs]
        self.d0_in_loop = self.lane_d0_in_loop[0]

    def costs(self, actions):
        """In-loop costs (lanes x n_envs,) of actions (lanes x n_envs, T, A) (a torch tensor, or anything
        array-like), from the start; lane after lane."""
        import torch

        a = torch.as_tensor(actions, dtype=torch.float64)
        if a.shape[0] != self.n_envs * self.lanes:
            raise ValueError(f"this problem simulates {self.n_envs * self.lanes} candidates at once, got {a.shape[0]}")
        final = self.sim.final_particles(a)
        self.evaluations += len(a)
        n = self.n_envs
        return torch.cat([c.in_loop_torch(final[l * n:(l + 1) * n]) for l, c in enumerate(self.lane_costs)])

    def evaluate(self, actions) -> np.ndarray:
        """Problem.evaluate's contract (numpy in, numpy costs out), no gradients."""
        import torch

        with torch.no_grad():
            return self.costs(actions).double().numpy()

    def close(self):
        self.sim.close()
