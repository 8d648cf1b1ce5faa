"""What every baseline shares: a hard simulator-rollout budget, the best-so-far trajectory, per-step records.

A baseline spends its budget in whole batches of `problem.n_envs` rollouts (the simulator rolls out that
many candidates at once); `Budget.evaluate` refuses a batch that would overrun, so the counted rollouts are
at most the budget, and exactly the budget when it is a multiple of the batch size.

The budget is simulator compute in units of one plain rollout. A gradient rollout (forward with checkpoints
plus backward through the differentiable simulator) costs several plain ones, so it is charged
`gradient_cost` of them (the profile's `optim.gradient_rollout_cost`, measured by bench/bench_gradients.py):
at equal budgets every method gets the same simulator time, not the same count of passes.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from types import SimpleNamespace

import numpy as np

from ..dcubed import Result, StepRecord, screens_paid_by


class BudgetExceeded(RuntimeError):
    pass


class Budget:
    def __init__(self, problem, budget: int, gradient_cost: float = 1.0):
        self.problem, self.budget = problem, int(budget)
        self.batch = int(problem.n_envs)
        self.gradient_cost = float(gradient_cost)  # plain rollouts charged per gradient rollout
        if self.budget < self.batch:
            raise ValueError(f"a budget of {self.budget} rollouts is less than one batch of {self.batch} candidates")
        self.evaluations = 0  # rollouts charged (plain-rollout units; a gradient rollout counts gradient_cost)
        self.gradient_rollouts = 0
        self.best_actions, self.best_cost = None, np.inf
        self.history: list[StepRecord] = []
        self.start = time.perf_counter()
        self._d0 = getattr(problem, "d0_in_loop", None)

    @property
    def batches_left(self) -> int:
        return int((self.budget - self.evaluations + 1e-9) // self.batch)

    @property
    def gradient_batches_left(self) -> int:
        """Batches of gradient rollouts the rest of the budget pays for."""
        return int((self.budget - self.evaluations + 1e-9) // (self.batch * self.gradient_cost))

    def evaluate(self, actions: np.ndarray) -> np.ndarray:
        """Roll out a batch (n_envs, T, A); update the best so far; return the in-loop costs."""
        self.check(len(actions))
        actions = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
        return self.charge(actions, self.problem.evaluate(actions))

    def screen(self, screen_problem, actions: np.ndarray, cost: float, keep: int) -> tuple[np.ndarray, np.ndarray]:
        """Roll out a batch on the screening simulator, charged `cost` plain rollouts each; return its costs and
        the indices of the `keep` lowest, lowest first (for the caller to roll out for real). The best so far is
        left alone: it is a trajectory the quick simulator scored."""
        charge = round(len(actions) * cost, 9)
        if self.evaluations + charge > self.budget + 1e-9:
            raise BudgetExceeded(f"{self.evaluations:g} + {charge:g} screening rollouts exceed the budget of "
                                 f"{self.budget}")
        costs = np.asarray(screen_problem.evaluate(np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)),
                           dtype=np.float64)
        self.evaluations = round(self.evaluations + charge, 9)
        return costs, np.argsort(costs, kind="stable")[:keep]

    def check(self, n: int, gradient: bool = False):
        """Refuse n more rollouts (gradient ones if `gradient`) when they would overrun the budget (before any
        is simulated)."""
        charge = n * (self.gradient_cost if gradient else 1.0)
        if self.evaluations + charge > self.budget + 1e-9:
            raise BudgetExceeded(f"{self.evaluations:g} + {charge:g} rollouts exceed the budget of {self.budget}")

    def charge(self, actions: np.ndarray, costs, gradient: bool = False) -> np.ndarray:
        """Count rollouts that were simulated (gradient rollouts at gradient_cost each) and keep the best."""
        self.check(len(actions), gradient)
        costs = np.asarray(costs, dtype=np.float64)
        self.evaluations += len(actions) * (self.gradient_cost if gradient else 1.0)
        self.gradient_rollouts += len(actions) if gradient else 0
        i = int(np.argmin(costs))
        if costs[i] < self.best_cost:
            self.best_actions, self.best_cost = np.asarray(actions[i], dtype=np.float64).copy(), float(costs[i])
        return costs

    def record(self, step: int, total: int, current_cost: float, batch_best: float, progress=None,
               should_stop=None, diffusion_step: int = 0) -> bool:
        """Log one iteration; returns True when the caller should stop (`should_stop()` said so)."""
        improvement = max(0.0, 1.0 - self.best_cost / max(self._d0, 1e-12)) if self._d0 else 0.0
        rec = StepRecord(step, diffusion_step, self.evaluations, self.best_cost, float(current_cost),
                         float(batch_best), time.perf_counter() - self.start, total, improvement)
        self.history.append(rec)
        if progress is not None:
            progress(rec)
        return bool(should_stop is not None and should_stop())

    def result(self, cancelled: bool = False) -> Result:
        return Result(self.best_actions, self.best_cost, self.evaluations, self.history, cancelled,
                      self.gradient_rollouts, self.gradient_cost)

    def state(self) -> dict:
        """What a resumed run needs of this budget (plain values, for GroupState's file)."""
        best = None if self.best_actions is None else self.best_actions.tolist()
        return {"evaluations": self.evaluations, "gradient_rollouts": self.gradient_rollouts, "best_actions": best,
                "best_cost": self.best_cost, "history": [asdict(h) for h in self.history],
                "elapsed_s": time.perf_counter() - self.start}

    def restore(self, state: dict):
        """Pick up where state() left off; the elapsed time of the records carries on from the saved one."""
        self.evaluations, self.best_cost = float(state["evaluations"]), float(state["best_cost"])
        self.gradient_rollouts = int(state.get("gradient_rollouts", 0))
        best = state["best_actions"]
        self.best_actions = None if best is None else np.asarray(best, dtype=np.float64)
        self.history = [StepRecord(**h) for h in state["history"]]
        self.start = time.perf_counter() - float(state["elapsed_s"])


@dataclass
class ScreenSettings:
    """The fields a baseline's config takes to screen its first batch as D-Cubed's `screen` does (dcubed.py):
    the first batch is drawn screened_count() large, rolled out on the profile's screening simulator
    (Problem(screen=True)) at screen_cost plain rollouts each, and the method's first update reads those
    costs, as it would read a first batch that large; the screen_keep lowest are rolled out for real, so the
    best trajectory so far is always one the quick simulator scored. The screen is sized to cost what the
    first batch would have: screen_keep + screened_count() x screen_cost <= samples."""

    screen: bool = False
    screen_keep: int = 2
    screen_cost: float = 1.0  # plain rollouts a screening rollout is charged (optim.screen_rollout_cost)

    def screened_count(self) -> int:
        """Candidates the first batch screens (0 when it does not: screen off, or no more than `samples`)."""
        if not self.screen:
            return 0
        if not (1 <= self.screen_keep <= self.samples and self.screen_cost > 0):
            raise ValueError(f"{type(self).__name__}: screen_keep must be 1 to samples = {self.samples} and "
                             f"screen_cost > 0 (got {self.screen_keep}, {self.screen_cost})")
        n = screens_paid_by(self.samples, self.screen_keep, self.screen_cost)
        return n if n > self.samples else 0


def check_screen_problem(cfg, screen_problem):
    """A screening config needs a screening problem of its screened_count() candidates."""
    n = cfg.screened_count()
    if n and (screen_problem is None or screen_problem.n_envs < n):
        raise ValueError(f"screening {n} candidates needs a screening problem of as many environments (got "
                         f"{getattr(screen_problem, 'n_envs', None)})")


def lane_budgets(problem, budget: int, seeds, gradient_cost: float = 1.0) -> list[Budget]:
    """One Budget per lane of a problem (DifferentiableProblem(lane_goals=...) runs several optimisations of a
    task in one batched simulation): each charged its own lane's n_envs rollouts, against its own d0."""
    lanes = getattr(problem, "lanes", 1)
    if len(seeds) != lanes:
        raise ValueError(f"{len(seeds)} seeds for a problem of {lanes} lane(s)")
    if lanes == 1:
        return [Budget(problem, budget, gradient_cost)]
    return [Budget(SimpleNamespace(n_envs=problem.n_envs, d0_in_loop=d0), budget, gradient_cost)
            for d0 in problem.lane_d0_in_loop]


def charge_lanes(budgets, actions, costs, step: int, total: int, progress=None, should_stop=None,
                 diffusion_step: int = 0, gradient: bool = False) -> bool:
    """Charge each lane's budget the rollouts of its slice of the batch (actions, costs: lanes x n, lane after
    lane; gradient rollouts if `gradient`) and record the iteration; True when the caller should stop."""
    n, stop = len(actions) // len(budgets), False
    for l, budget in enumerate(budgets):
        lane = slice(l * n, (l + 1) * n)
        budget.charge(actions[lane], costs[lane], gradient)
        stop |= budget.record(step, total, float(np.mean(costs[lane])), float(np.min(costs[lane])), progress,
                              should_stop, diffusion_step)
    return stop


def softmin_weights(costs: np.ndarray, temperature: float) -> np.ndarray:
    """exp(-(S - min S) / (temperature * (max S - min S))), normalised: the MPPI / path-integral weights,
    with the temperature relative to the batch's cost spread so that it means the same on every task."""
    spread = max(float(costs.max() - costs.min()), 1e-12)
    w = np.exp(-(costs - costs.min()) / (temperature * spread))
    return w / w.sum()
