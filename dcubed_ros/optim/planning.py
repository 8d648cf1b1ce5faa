"""Planning as the `planner` node and `dcubed plan` do it, without ROS: optimise, then turn the action
sequence into the open-loop joint trajectory the hand executes, and save what a person wants to look at.

    plan = make_plan(PlanRequest(task="folding", goal_index=0))
    save_plan(plan, "runs/folding-0")      # actions.npy, trajectory.json, curve.png, rollout.mp4, summary.json

The trajectory holds absolute joint positions (sim convention, radians) at every env step, named as in the
hand table (`left_` prefix for a left hand), plus the wrist's motion as `base_x/y/z` (displacement from the
start, sim units) and `base_rx/ry/rz` (rotation vector from the start), which the LEAP hand cannot execute
and the driver leaves out.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .. import config
from ..hand import joint_names
from ..hand.rotations import matrix_to_axis_angle
from ..sim.hand_rig import HandRig
from ..sim.tasks import build_scene, get_task
from .problem import Problem

# D-Cubed and its ablations (over raw actions instead of skills; with extra gradient guidance), the baselines,
# then the reference of no motion
DCUBED_VARIANTS = ("dcubed", "dcubed_raw", "dcubed_grad", "dcubed_strided")
METHODS = DCUBED_VARIANTS + ("mppi", "skill_mppi", "diffusion_es", "ldm_guidance", "grad_opt", "hold_still")
# methods with the two-hand `coupled_hands` option (latents.coupled_indices); a request may set it for these only
COUPLING_METHODS = DCUBED_VARIANTS + ("mppi", "skill_mppi", "diffusion_es")
# methods that roll out through the differentiable simulator: each such rollout is charged the profile's
# optim.gradient_rollout_cost plain rollouts (measured by bench/bench_gradients.py), so budgets are compute
GRADIENT_METHODS = ("dcubed_grad", "ldm_guidance", "grad_opt")
BASE_NAMES = ("base_x", "base_y", "base_z", "base_rx", "base_ry", "base_rz")


@dataclass
class PlanRequest:
    task: str = "folding"
    goal_index: int = 0
    method: str = "dcubed"
    profile: str = "quick"
    seed: int = 0
    budget: int = 0  # simulator rollouts; 0 = the profile's default
    arch: str | None = None
    samples: int | None = None  # D-Cubed's B; None = the profile's
    base: str = "free"  # free: the task's action space; fixed: the wrist held (what a LEAP hand with no arm can do)
    goal_name: str = ""  # an imported goal (sim/user_goals.py) instead of the stored goal goal_index
    goal_points: np.ndarray | None = None  # or a goal cloud (N, 3), task frame; one kind of goal only
    coupled_hands: float | None = None  # two-hand tasks: share of candidates whose hands mirror; None = the profile's

    def goal_kind(self) -> str:
        return "cloud" if self.goal_points is not None else "name" if self.goal_name else "index"

    def summary(self) -> dict:
        """The request as plain values (a goal cloud as its point count), for JSON files."""
        out = asdict(self)
        out["goal_points"] = None if self.goal_points is None else int(len(self.goal_points))
        return out


@dataclass
class Plan:
    request: PlanRequest
    actions: np.ndarray  # (T, A)
    joint_names: list[str]
    positions: np.ndarray  # (T + 1, J): the start, then after every env step
    cost: float  # in-loop cost of the actions
    d0: float  # metric distance of the start to the goal
    final_distance: float  # metric distance of the plan's final state
    improvement: float  # max(0, (d0 - dT) / d0)
    evaluations: float  # rollouts charged (a gradient rollout counts gradient_cost plain ones)
    history: list = field(default_factory=list)  # one record per optimisation step
    cancelled: bool = False
    elapsed_s: float = 0.0
    final_particles: np.ndarray | None = None
    gradient_rollouts: int = 0  # of the evaluations, passes through the differentiable simulator
    gradient_cost: float = 1.0  # plain rollouts charged for each of them


class InvalidRequest(ValueError):
    """A plan request that cannot run (unknown task, goal, method or profile; a negative budget or sample count).
    Its message is what the user reads, from `dcubed demo` and from the planner's Plan action alike."""


def resolve_goal(req: PlanRequest) -> np.ndarray | None:
    """The goal cloud of a request by name or cloud (checked: user_goals.check_goal_cloud); None for a stored
    goal index (the problems load it)."""
    from ..sim import user_goals

    if req.goal_points is not None:
        return user_goals.check_goal_cloud(req.goal_points, "the goal cloud", req.profile)
    if req.goal_name:
        return user_goals.load_named_goal(req.task, req.goal_name, req.profile)
    return None


def check_request(req: PlanRequest) -> PlanRequest:
    """Raise InvalidRequest unless `req` names a task, goal, method and profile that exist and a budget and
    sample count of 0 (the profile's default) or more. Cheap (no simulator), so callers check before they
    start processes: a typo is reported at once instead of by a plan process minutes later."""
    from ..sim import goals

    try:
        get_task(req.task, req.base or "free")
        optimiser_settings(req.method, req.profile)
        n = len(goals.load(req.task, req.profile)["goals"])
    except (ValueError, FileNotFoundError) as e:
        raise InvalidRequest(str(e)) from None
    if not 0 <= int(req.goal_index) < n:
        raise InvalidRequest(f"task {req.task!r} has goals 0..{n - 1}, not {req.goal_index}")
    if req.goal_name and req.goal_points is not None:
        raise InvalidRequest("give one goal: a goal name or a goal cloud, not both")
    if req.goal_kind() != "index" and int(req.goal_index) != 0:
        raise InvalidRequest(f"give one goal: goal index {req.goal_index} or a goal {req.goal_kind()}, not both")
    try:
        resolve_goal(req)
    except ValueError as e:
        raise InvalidRequest(str(e)) from None
    for name in ("budget", "samples"):
        if int(getattr(req, name) or 0) < 0:
            raise InvalidRequest(f"{name} must be 0 (the profile's default) or more, not {getattr(req, name)}")
    if req.coupled_hands is not None:
        share = float(req.coupled_hands)
        if not 0.0 <= share <= 1.0:  # also NaN
            raise InvalidRequest(f"coupled_hands is a share of the candidates in [0, 1], not {req.coupled_hands}")
        if req.method not in COUPLING_METHODS:
            raise InvalidRequest(f"method {req.method!r} has no coupled_hands setting (these do: "
                                 f"{', '.join(COUPLING_METHODS)})")
    return req


def rollout_budget(req: PlanRequest) -> int:
    """The simulator rollouts `req` may spend: its budget, or its method's default in its profile (D-Cubed's
    default_budget; without one, what its evaluations take, rounded up: a screened first batch is charged a
    fraction of a rollout short of a whole one)."""
    if req.budget:
        return int(req.budget)
    if req.method in DCUBED_VARIANTS:
        cfg = dcubed_config(req)
        return int(cfg.default_budget) if cfg.default_budget else math.ceil(cfg.budget() - 1e-9)
    return int(baseline_config(req).budget)


def optimiser_settings(method: str, profile: str) -> dict:
    """The profile's settings of `method` (config/profiles.yaml `optim`), with the profile's gradient rollout
    cost for the methods that use gradients."""
    settings = config.profile(profile).get("optim", {})
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; available: {', '.join(METHODS)}")
    out = dict(settings.get(method, {}))
    if method in GRADIENT_METHODS:
        out.setdefault("gradient_cost", float(settings.get("gradient_rollout_cost", 1.0)))
    if out.get("screen"):
        out.setdefault("screen_cost", float(settings["screen_rollout_cost"]))
    return out


# settings only a two-hand task reads: a one-hand task's rows do not change with them
TWO_HAND_SETTINGS = ("coupled_hands",)

# D-Cubed's settings of a second LDM: with second_ldm_in_rounds a run of one round reads none of them
SECOND_LDM_SETTINGS = ("first_second_ldm", "second_ldm_rounds", "second_ldm", "follow_best_prior",
                       "second_ldm_in_rounds")

# A code change that alters what a method's settings produce (the same settings and seed, other samples) bumps
# the method's revision here; it enters the digest from 2 on, so the rows of an earlier revision become
# another measurement, as a changed setting makes them. D-Cubed's 2 (commit 4e4b244): the first batch's extra
# samples (fill_budget) come from a random stream of their own; before, they came from the run's own stream
# (seed + 2^32, of which torch keeps the low 32 bits), so a row of revision 1 is not what today's code draws.
CODE_REVISIONS = {"dcubed": 2, "dcubed_raw": 2, "dcubed_grad": 2}


def settings_digest(method: str, profile: str, task: str | None = None, without_two_hand: bool = False,
                    budget: int | None = None, revision: int | None = None) -> str:
    """A short digest of `method`'s settings in `profile` (optimiser_settings): evaluation rows record it, so a
    changed setting makes the old rows another measurement instead of mixing with the new ones. The default
    budget is left out: a row keys the budget it ran at on its own. With `task`, the settings that task does
    not read are left out too (TWO_HAND_SETTINGS on a one-hand task); `without_two_hand` leaves them out for
    every task (the settings as they were before those existed). With `budget`, a method's run_budget enters
    as the restarts it makes at that budget, and not at all where it makes one run (budget 30 of run_budget
    30 is the run without it; nor does fresh_rounds then, nor SECOND_LDM_SETTINGS with second_ldm_in_rounds).
    A method's CODE_REVISIONS entry enters too; with `revision` the digest is the one that revision's code
    recorded (1: the first, as rows from before revisions were recorded)."""
    import hashlib

    unread = ("budget", "default_budget")
    if without_two_hand or (task is not None and get_task(task).n_hands < 2):
        unread += TWO_HAND_SETTINGS
    settings = {k: v for k, v in optimiser_settings(method, profile).items() if k not in unread}
    one_round = int(settings.get("restarts", 1)) <= 1 and not settings.get("run_budget")
    if budget and settings.get("run_budget"):
        from .dcubed import restarts_for

        restarts = restarts_for(budget, settings.pop("run_budget"))
        one_round = restarts <= 1
        if restarts > 1:
            settings["restarts"] = restarts
        else:  # one round: how later rounds would go changes nothing
            settings.pop("fresh_rounds", None)
    if one_round and settings.get("second_ldm_in_rounds"):  # nor a second LDM kept for rounds
        for key in SECOND_LDM_SETTINGS:
            settings.pop(key, None)
    revision = CODE_REVISIONS.get(method, 1) if revision is None else int(revision)
    if revision > 1:
        settings["code_revision"] = revision
    text = json.dumps(settings, sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:10]


def joint_trajectory(task: str, profile: str, actions: np.ndarray, base: str = "free"):
    """Joint names and absolute positions (T + 1, J) that an action sequence (T, A) drives the hands through;
    the wrist's six (base_x .. base_rz, relative to where the task places it) only where it moves, so a
    fixed-base plan names exactly the joints a LEAP hand has."""
    spec = get_task(task, base)
    scene = build_scene(spec, profile)
    act = config.profile(profile)["action"]
    rig = HandRig(1, scene.hands, scene.hand_scale, scene.fixed_base, 1, act["joint_delta_rad"],
                  act["base_translation"], act["base_rotation_rad"])
    names = []
    for side in rig.sides:
        prefix = "left_" if side == "left" else ""
        names += joint_names(side) + ([] if spec.fixed_base else [prefix + n for n in BASE_NAMES])
    R0, t0 = rig.base_R[0].copy(), rig.base_t[0].copy()

    def snapshot():
        row = []
        for h in range(rig.H):
            row += list(rig.q[0, h])
            if not spec.fixed_base:
                row += list(rig.base_t[0, h] - t0[h]) + list(matrix_to_axis_angle(rig.base_R[0, h] @ R0[h].T))
        return row

    rows = [snapshot()]
    for a in np.clip(np.asarray(actions, dtype=np.float64), -1, 1):
        rig.step(a[None])
        rows.append(snapshot())
    return names, np.array(rows)


def wrist_paths(joint_names, positions) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The wrists' timed paths of a trajectory with base joints: {wrist name: (translation (T + 1, 3) in sim
    units, orientation (T + 1, 4) quaternion x y z w)}, each relative to where the task places that wrist
    (base_x .. base_z and the axis-angle base_rx .. base_rz of the joint trajectory); {} for a fixed base.
    This is what an arm under the hand would follow (the planner publishes it beside the joint trajectory)."""
    from ..hand.rotations import axis_angle_to_quaternion

    col = {str(n): i for i, n in enumerate(joint_names)}
    pos = np.asarray(positions, dtype=np.float64)
    out = {}
    for prefix in ("", "left_"):
        names = [prefix + n for n in BASE_NAMES]
        if all(n in col for n in names):
            cols = [col[n] for n in names]
            out[prefix + "wrist"] = (pos[:, cols[:3]], axis_angle_to_quaternion(pos[:, cols[3:]]))
    return out


def planned_base(task: str, joint_names) -> str:
    """How a trajectory (e.g. read from a log) was planned: a single-hand one without wrist joints had its
    base fixed."""
    wrist = any(str(n).startswith("base_") for n in joint_names)
    return "fixed" if not wrist and get_task(task).n_hands == 1 else "free"


def actions_from_trajectory(task: str, profile: str, names, positions, base: str | None = None) -> np.ndarray:
    """The inverse of `joint_trajectory`: per-step actions (T, A) that drive the task's hands through
    recorded absolute positions (T + 1, J) (e.g. a trajectory read back from a log). `base` None: a
    single-hand trajectory without wrist joints was planned with the base fixed."""
    from ..hand.rotations import axis_angle_to_matrix

    base = planned_base(task, names) if base is None else base
    spec = get_task(task, base)
    act = config.profile(profile)["action"]
    per = 16 if spec.fixed_base else 22
    expected, _ = joint_trajectory(task, profile, np.zeros((0, spec.n_hands * per)), base)
    col = {n: i for i, n in enumerate(names)}
    missing = [n for n in expected if n not in col]
    if missing:
        raise ValueError(f"the trajectory lacks joints of task {task!r}: {', '.join(missing[:4])}...")
    pos = np.asarray(positions, dtype=np.float64)
    per_hand = []
    for h in range(spec.n_hands):
        hand = expected[h * per:(h + 1) * per]
        q = pos[:, [col[n] for n in hand[:16]]]
        parts = [np.diff(q, axis=0) / act["joint_delta_rad"]]
        if not spec.fixed_base:
            t = pos[:, [col[n] for n in hand[16:19]]]
            R = axis_angle_to_matrix(pos[:, [col[n] for n in hand[19:22]]])
            step_rot = matrix_to_axis_angle(R[1:] @ np.swapaxes(R[:-1], -1, -2))
            parts += [np.diff(t, axis=0) / act["base_translation"], step_rot / act["base_rotation_rad"]]
        per_hand.append(np.concatenate(parts, axis=1))
    return np.clip(np.concatenate(per_hand, axis=1), -1.0, 1.0)


def _with_request(cfg, req: PlanRequest):
    """`cfg` (any method's settings) with what every request may set: its seed, B, and coupled hands."""
    cfg.seed = req.seed
    cfg.samples = int(req.samples or cfg.samples)
    if req.coupled_hands is not None:
        cfg.coupled_hands = float(req.coupled_hands)
    return cfg


def dcubed_config(req: PlanRequest):
    """D-Cubed's (or a variant's) settings for `req`: its config's defaults, the profile's settings, then the
    request's (B, and K fitted to the budget)."""
    from .dcubed import DCubedConfig

    cfg = _with_request(DCubedConfig(**optimiser_settings(req.method, req.profile)), req)
    budget = int(req.budget or cfg.default_budget)
    return cfg.fit_budget(budget) if budget else cfg


def baseline_config(req: PlanRequest):
    """A baseline's settings for `req`: its config's defaults, the profile's settings, then the request's."""
    from .baselines import BASELINES

    cfg = _with_request(BASELINES[req.method][0](**optimiser_settings(req.method, req.profile)), req)
    cfg.budget = int(req.budget or cfg.budget)
    return cfg


def baseline_batch(cfg) -> int:
    """How many candidates a baseline's problem simulates at once: its batch_size() where B follows from the
    budget (the guided LDM), else its samples."""
    return cfg.batch_size() if hasattr(cfg, "batch_size") else cfg.samples


def second_ldm_of(cfg, skills, method: str = "dcubed"):
    """The second LDM (as Skills over the same VAE) a config draws from -- D-Cubed's first_second_ldm and
    second_ldm_rounds, a baseline's second_ldm_rounds -- loaded from its `second_ldm` file in the skills'
    folder; None where it draws from none."""
    from ..skills.pretrained import load_second_ldm

    if not getattr(cfg, "uses_second_ldm", lambda: False)():  # DCubedConfig's, rounds.SecondPriorRounds'
        return None
    if not cfg.second_ldm:
        raise ValueError(f"{method}: first_second_ldm and second_ldm_rounds draw from a second LDM; set "
                         f"optim.{method}.second_ldm (config/profiles.yaml) to its checkpoint in the skills' folder")
    path = Path(cfg.second_ldm)
    if not path.is_absolute() and skills.files:
        path = Path(skills.files[0]).parent / path
    return load_second_ldm(path, skills)


def make_plan(req: PlanRequest, progress=None, should_stop=None, skills=None) -> Plan:
    """Run the optimisation of `req`. `progress(record)` after every step; `should_stop()` cancels."""
    from ..skills.pretrained import load_skills
    from ..skills.raw_diffusion import load_raw_actions
    from .baselines import BASELINES
    from .baselines.rounds import run_in_rounds
    from .dcubed import DCubed
    from .problem import DifferentiableProblem

    check_request(req)
    if req.method in DCUBED_VARIANTS:
        cfg = dcubed_config(req)
        # room for B candidates and their predicted mean in one batch (DCubed._select), or the first batch
        samples, needs_skills, differentiable = max(cfg.samples + 1, cfg.first_batch()), True, False
    else:
        _, opt_cls, needs_skills = BASELINES[req.method]
        cfg = baseline_config(req)
        samples = baseline_batch(cfg)
        differentiable = getattr(opt_cls, "differentiable", False)
    if req.method == "dcubed_raw":
        skills = load_raw_actions(req.profile)  # the ablation's diffusion model over raw actions
    elif needs_skills:
        skills = skills or load_skills(req.profile)
    second_ldm = second_ldm_of(cfg, skills, req.method) if skills is not None else None
    start = time.perf_counter()
    problem_cls = DifferentiableProblem if differentiable else Problem
    base, goal = req.base or "free", resolve_goal(req)
    problem = problem_cls(req.task, req.goal_index, req.profile, n_envs=samples, arch=req.arch, base=base, goal=goal)
    # the plan is scored in the batch simulator's first environment (one simulator, one kernel compile), except
    # a gradient method's, whose differentiable simulator takes whole batches
    score_problem = Problem(req.task, req.goal_index, req.profile, n_envs=1, arch=req.arch, base=base,
                            goal=goal) if differentiable else problem
    grad_problem = screen_problem = None
    try:
        if req.method in DCUBED_VARIANTS:
            if cfg.guidance_scale > 0:
                grad_problem = DifferentiableProblem(req.task, req.goal_index, req.profile, n_envs=1, arch=req.arch,
                                                     base=base, goal=goal)
            if cfg.screen_envs():
                screen_problem = Problem(req.task, req.goal_index, req.profile, n_envs=cfg.screen_envs(),
                                         arch=req.arch, base=base, goal=goal, screen=True)
            result = DCubed(skills, problem, None, cfg, grad_problem, screen_problem, second_ldm).run(progress,
                                                                                                   should_stop)
        else:
            kwargs = {}
            if getattr(cfg, "screened_count", lambda: 0)():  # the baselines that screen as D-Cubed does
                kwargs["screen_problem"] = screen_problem = Problem(
                    req.task, req.goal_index, req.profile, n_envs=cfg.screened_count(), arch=req.arch, base=base,
                    goal=goal, screen=True)
            if getattr(cfg, "first_second_ldm", 0):  # Diffusion-ES's share of the second LDM in every population
                kwargs["second_ldm"] = second_ldm
            result = run_in_rounds(lambda c, sk=skills: opt_cls(problem, c, skills=sk, **kwargs), cfg, progress,
                                   should_stop, second_ldm)
        final = score_problem.rollout(result.actions[None])[0]
        d0 = score_problem.d0
        dT = float(score_problem.metric(final))
    finally:
        for p in (problem, grad_problem, screen_problem, score_problem if score_problem is not problem else None):
            if p is not None:
                p.close()
    names, positions = joint_trajectory(req.task, req.profile, result.actions, base)
    return Plan(req, result.actions, names, positions, result.cost, d0, dT,
                float(max(0.0, (d0 - dT) / max(d0, 1e-12))), result.evaluations,
                [asdict(r) for r in result.history], result.cancelled, time.perf_counter() - start, final,
                result.gradient_rollouts, result.gradient_cost)


def save_plan(plan: Plan, out_dir, step_duration_s: float = 0.05, render: bool = True) -> dict:
    """Write the plan's files into out_dir; returns {name: path}.

    They are written into `<out_dir>.partial` first and moved into out_dir when all are there (summary.json
    last), so a process killed while saving leaves a `.partial` folder, never a run folder that looks complete.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    names = {"actions": "actions.npy", "trajectory": "trajectory.json", "curve": "curve.png",
             "summary": "summary.json"}
    np.save(tmp / names["actions"], plan.actions.astype(np.float32))
    with open(tmp / names["trajectory"], "w") as f:
        json.dump({"joint_names": plan.joint_names, "step_duration_s": step_duration_s,
                   "time_from_start_s": [i * step_duration_s for i in range(len(plan.positions))],
                   "positions": np.round(plan.positions, 6).tolist()}, f)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ev = [h["evaluations"] for h in plan.history]
    ax.plot(ev, [h["best_cost"] for h in plan.history], "o-", label="best so far (in-loop cost)")
    ax.plot(ev, [h["batch_best"] for h in plan.history], ".", alpha=0.6, label="best of the step's samples")
    ax.set_xlabel("simulator rollouts")
    ax.set_ylabel("Sinkhorn cost")
    ax.set_title(f"{plan.request.method} on {plan.request.task} goal {plan.request.goal_index}: "
                 f"improvement {plan.improvement:.3f}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(tmp / names["curve"], dpi=110)
    plt.close(fig)
    if render:
        names["video"] = Path(render_plan(plan, tmp / "rollout.mp4")).name
    paths = {k: out / v for k, v in names.items()}
    summary = {"request": plan.request.summary(), "cost": plan.cost, "d0": plan.d0,
               "final_distance": plan.final_distance, "normalised_improvement": plan.improvement,
               "evaluations": plan.evaluations, "cancelled": plan.cancelled, "elapsed_s": plan.elapsed_s,
               "history": plan.history, "files": {k: str(v) for k, v in paths.items()}}
    with open(tmp / names["summary"], "w") as f:
        json.dump(summary, f, indent=1)
    if not out.exists():
        os.replace(tmp, out)  # one atomic rename
    else:  # a folder already there: move file by file, the summary last
        for name in sorted(names.values(), key=lambda n: n == names["summary"]):
            os.replace(tmp / name, out / name)
        shutil.rmtree(tmp, ignore_errors=True)
    return paths


def render_plan(plan: Plan, path, every: int = 3):
    """A video of the plan's rollout beside its goal (front and top views)."""
    from ..sim.goals import load_goal
    from ..sim.render import render_views, write_video
    from ..sim.tasks import make_simulator

    req = plan.request
    sim = make_simulator(req.task, req.profile, n_envs=1, arch=req.arch, base=req.base or "free")
    goal = resolve_goal(req)
    goal = load_goal(req.task, req.goal_index, req.profile) if goal is None else goal
    label = {"index": f"goal {req.goal_index}", "name": f"goal {req.goal_name}", "cloud": "goal cloud"}[req.goal_kind()]
    goal_panel = render_views(goal, None, views=("front",), title=label)
    frames = []

    def frame(i, s):
        if i % every == 0 or i == len(plan.actions) - 1:
            img = s.render(views=("front", "top"), title=f"{req.task} step {i + 1}")
            frames.append(np.concatenate([img, goal_panel], axis=1))

    try:
        sim.rollout(plan.actions[None], callback=frame)
    finally:
        sim.close()
    return write_video(frames, path, fps=15)
