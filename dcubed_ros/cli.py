"""The `dcubed` command: one entry point for the library's jobs (each subcommand explains itself with --help)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def _add_common(p: argparse.ArgumentParser):
    p.add_argument("--profile", default="quick", choices=["quick", "paper"],
                   help="simulation settings: quick (CPU-sized) or paper (the paper's; for a GPU). Default: quick")
    p.add_argument("--arch", default="auto", choices=["auto", "cpu", "cuda"],
                   help="Taichi backend; auto picks cuda when a GPU is usable. Default: auto")


def cmd_render(args) -> int:
    """Roll out an action sequence in the simulator and write a video of it."""
    from tqdm import tqdm

    from .sim import Simulator
    from .sim.demos import SCENES
    from .sim.render import write_video
    from . import config

    if args.scene not in SCENES:
        print(f"dcubed render: unknown scene {args.scene!r}; choose from {', '.join(SCENES)}", file=sys.stderr)
        return 2
    make_scene, scripted = SCENES[args.scene]
    particles = int(config.profile(args.profile)["sim"]["particles"] * args.particle_factor)
    sim = Simulator(make_scene(particles), n_envs=1, profile=args.profile, arch=args.arch)
    if args.actions:
        path = Path(args.actions)
        if not path.is_file():
            print(f"dcubed render: action file {path} does not exist", file=sys.stderr)
            return 2
        actions = np.load(path)
        if actions.ndim == 2:
            actions = actions[None]
    else:
        actions = scripted(args.steps, sim.action_dim)[None]
    try:
        actions = sim.check_actions(actions, n_steps=actions.shape[1])
    except ValueError as e:
        print(f"dcubed render: {path if args.actions else 'actions'}: {e}", file=sys.stderr)
        return 2
    views = tuple(args.views.split(","))
    frames = [sim.render(views=views, title=f"{args.scene} step 0")]
    bar = tqdm(total=actions.shape[1], desc=f"rollout ({sim.arch})", unit="step")

    def on_step(i, s):
        bar.update(1)
        if (i + 1) % args.every == 0 or i + 1 == actions.shape[1]:
            frames.append(s.render(views=views, title=f"{args.scene} step {i + 1}"))

    sim.rollout(actions, callback=on_step)
    bar.close()
    out = write_video(frames, args.out, fps=args.fps)
    print(f"wrote {out} ({len(frames)} frames, {actions.shape[1]} env steps, {sim.N} particles, {args.profile} profile)")
    return 0


def task_names(arg: str | None, default: list[str]) -> list[str] | None:
    """The comma-separated --tasks value as registered task names: the paper's capitalised names (Folding,
    Rope) are accepted, and an unknown name is reported before any simulation or worker starts (None)."""
    from .sim.tasks import TASKS

    if not arg or arg == "all":
        return list(default)
    names = [n.strip().lower() for n in arg.split(",") if n.strip()]
    unknown = [n for n in names if n not in TASKS]
    if unknown or not names:
        print(f"dcubed: unknown task(s) {', '.join(unknown) or repr(arg)}; the tasks are {', '.join(TASKS)}",
              file=sys.stderr)
        return None
    return names


def cmd_goals(args) -> int:
    """Regenerate the tasks' goal shapes from their scripted demonstrations, with d0, and draw the contact sheet."""
    from tqdm import tqdm

    from .optim.cost import ShapeCost
    from .sim import goals
    from .sim.tasks import TASKS, build_scene, get_task

    names = task_names(args.tasks, list(TASKS))
    if names is None:
        return 2
    for name in names:
        spec = get_task(name)
        bar = tqdm(total=spec.horizon, desc=f"{name}: 5 demonstrations", unit="step")
        data = goals.generate(name, args.profile, arch=args.arch, progress=lambda i, s: bar.update(1))
        bar.close()
        start = build_scene(spec, args.profile).particles
        d0 = [float(ShapeCost(g, len(start), args.profile).metric(start)) for g in data["goals"]]
        path = goals.save(name, args.profile, data, d0)
        print(f"{name}: wrote {path} (d0 = {', '.join(f'{d:.4f}' for d in d0)})")
    if not args.no_sheet:
        out = goals.contact_sheet(args.profile, Path(args.sheet or f"docs/tasks_{args.profile}.png"))
        print(f"contact sheet: {out}")
    return 0


def cmd_goals_user(args) -> int:
    """Goals of your own: `import` a mesh (.ply/.obj/.stl, sampled through its volume) or a point cloud
    (.npy/.ply) for a task under a name the planner accepts (Plan goal_name, PlanRequest.goal_name), placed
    with its centroid on the task's start shape (or --as-is), scaled about its centroid and offset; `list`
    shows the imported ones. They live in the user data folder ($DCUBED_DATA_DIR, else
    ~/.local/share/dcubed_ros), beside the shipped goals, never in the package."""
    from .sim import user_goals

    if args.goals_command == "list":
        found = user_goals.list_goals(args.task)
        for g in found:
            print(f"{g['task']:>9s}  {g['name']:<20s} {g.get('points', '?'):>6} points  {g.get('kind', '?')}, "
                  f"scale {g.get('scale', 1):g}, from {g.get('source', '?')}")
        if not found:
            print(f"no imported goals in {user_goals.data_dir() / 'goals'}")
        return 0
    try:
        path = user_goals.import_goal(args.file, args.task, args.name, args.scale, args.offset, args.as_is,
                                      args.profile)
    except ValueError as e:  # GoalError, or an unknown task
        print(f"dcubed goals import: {e}", file=sys.stderr)
        return 2
    print(f"wrote {path}: goal {args.name!r} of task {args.task}; plan it with goal_name {args.name!r} "
          f"(Plan action) or PlanRequest(goal_name=...)")
    return 0


def cmd_sheet(args) -> int:
    """Draw the contact sheet of the shipped goals (every task's start and its five goals)."""
    from .sim import goals

    out = goals.contact_sheet(args.profile, Path(args.out or f"docs/tasks_{args.profile}.png"))
    print(f"contact sheet: {out}")
    return 0


def cmd_demo(args) -> int:
    """The main job: planner (D-Cubed), leap_driver on the simulated bus and recorder as real ROS 2 nodes;
    the plan is executed on the simulated hand and everything lands in one run folder. It fails fast and
    says why: a bad request exits 2 before any node starts; a node that exits, a plan that fails or is later
    than its deadline, an execution that ends with an error code, or Ctrl-C stops the other nodes cleanly,
    writes summary.json with the failure and exits 1 (130 on Ctrl-C)."""
    from .demo import run_demo
    from .optim.planning import InvalidRequest

    for name in ("plan_timeout", "path_tolerance"):
        if getattr(args, name) < 0:
            print(f"dcubed demo: error: --{name.replace('_', '-')} must be 0 or more", file=sys.stderr)
            return 2
    try:
        summary = run_demo(args.task, args.goal, args.profile, args.budget, args.samples, args.out,
                           "" if args.arch == "auto" else args.arch, timeout_s=args.plan_timeout, method=args.method,
                           path_tolerance=args.path_tolerance, base=args.base)
    except InvalidRequest as e:
        print(f"dcubed demo: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # before any node started
        print("dcubed demo: interrupted", file=sys.stderr)
        return 130
    failure = summary.get("failure")
    if failure:
        print(f"FAILED ({failure['stage']}): {failure['message']}", file=sys.stderr)
        if failure["detail"]:
            print("  " + failure["detail"].rstrip().replace("\n", "\n  "), file=sys.stderr)
        if failure["log"]:
            print(f"  log: {failure['log']}", file=sys.stderr)
        print(f"  summary: {summary['run_dir']}/summary.json; recorded: {', '.join(summary['mcap']) or 'nothing'}",
              file=sys.stderr)
        return failure["exit_code"]
    plan = summary.get("plan", {})
    print(f"done: normalised improvement {plan.get('normalised_improvement', float('nan')):.3f}, "
          f"video {plan.get('files', {}).get('video')}, log {', '.join(summary['mcap']) or 'none'}")
    return 0


def cmd_log(args) -> int:
    """Inspect or mend MCAP logs: `info` prints a log's (or a run folder's) topics, types, message counts and
    duration, and whether it was cut off; `recover` rewrites a log cut off by a crash (no summary or footer,
    which rosbags and seeking MCAP readers refuse) into a complete one with every message before the damage."""
    from .logs import LogError
    from .logs.recover import describe, recover

    try:
        if args.log_command == "info":
            print(describe(args.path))
            return 0
        rec = recover(args.input, args.output, force=args.force)
    except LogError as e:
        print(f"dcubed log {args.log_command}: {e}", file=sys.stderr)
        return 1
    if rec.output is None:
        print(f"{rec.source} is complete ({rec.messages} messages): nothing to recover (--force rewrites it anyway)")
        return 0
    print(f"{rec.source}: {rec.problem or 'complete'}\nwrote {rec.output}: {rec.messages} messages, complete")
    return 0


def cmd_replay(args) -> int:
    """Replay a recorded run in the simulator: the log's trajectory is rolled out in its task and rendered
    beside a plot of commanded vs measured joint angles."""
    import cv2

    from .logs.reader import LogError, open_log
    from .logs.replay_sim import plot_joint_tracking, recorded_trajectory
    from .optim.planning import actions_from_trajectory, planned_base
    from .sim.render import write_video
    from .sim.tasks import make_simulator

    try:
        names, _, positions = recorded_trajectory(args.log)
        meta = open_log(args.log).metadata().get("dcubed_run", {})
    except (LogError, OSError) as e:
        print(f"dcubed replay: {e}", file=sys.stderr)
        return 2
    task = args.task or meta.get("task") or "folding"
    out = Path(args.render)
    plot = plot_joint_tracking(args.log, out.with_suffix(".tracking.png"))
    actions = actions_from_trajectory(task, args.profile, names, positions)
    panel = cv2.imread(str(out.with_suffix(".tracking.png")))
    sim = make_simulator(task, args.profile, n_envs=1, arch=args.arch, base=planned_base(task, names))
    frames = []

    def frame(i, s):
        if i % args.every == 0 or i == len(actions) - 1:
            img = s.render(views=("front", "top"), title=f"replay of {Path(args.log).name}: {task} step {i + 1}")
            side = cv2.resize(panel, (int(panel.shape[1] * img.shape[0] / panel.shape[0]), img.shape[0]))
            frames.append(np.concatenate([img, side], axis=1))

    sim.rollout(actions[None], callback=frame)
    write_video(frames, out, fps=args.fps)
    print(f"wrote {out} ({len(frames)} frames, task {task}) and {plot.get('path', out.with_suffix('.tracking.png'))}")
    return 0


def default_budget(profile: str) -> int:
    """D-Cubed's rollouts in the profile: the budget every method of an evaluation gets unless told."""
    from .optim.planning import PlanRequest, rollout_budget

    return rollout_budget(PlanRequest(method="dcubed", profile=profile))


def cmd_eval(args) -> int:
    """Evaluate methods on tasks x goals x seeds at one simulator budget; resumable (results.jsonl),
    summarised as a Markdown table (table.md) and a report (report.md with the IQM of each method and its 95%
    bootstrap CI, iqm.png, the ablation plots the rows allow, improvement_steps.png) in --out. Runs go to local
    processes (--workers) or to a Ray cluster (--ray). --report-only redraws table and report from the
    results already in --out without running anything; --sheet draws the results sheet (sheet.png)."""
    from .optim.evaluate import PAPER_TASK_ORDER, evaluate, load_results, current_rows, table

    out = Path(args.out)
    if args.sheet:
        from .optim.results_sheet import write_sheet

        rows, _ = current_rows(load_results(out / "results.jsonl"))
        path = write_sheet(rows, out, args.budget or None)
        if path is None:
            print(f"dcubed eval --sheet: no task in {out / 'results.jsonl'} has a D-Cubed run and a baseline run of "
                  f"the same goal and seed with their plans saved (plans/), at budget {args.budget or 'the largest'}",
                  file=sys.stderr)
            return 1
        print(f"results sheet: {path}\n" + (out / "sheet.md").read_text())
        return 0
    if args.report_only:
        from .optim.report import write_report

        rows, older = current_rows(load_results(out / "results.jsonl"))
        if older:
            print(f"{older} rows of {out / 'results.jsonl'} were measured on goal files or method settings other "
                  f"than the shipped ones: left out of the table and the report")
        if not rows:
            print(f"dcubed eval --report-only: no results on the shipped goals and settings in {out / 'results.jsonl'}",
                  file=sys.stderr)
            return 1
        (out / "table.md").write_text(table(rows))
        write_report(rows, out)
        print((out / "table.md").read_text())
        return 0
    from .optim.planning import METHODS

    methods = args.methods.split(",")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        print(f"dcubed eval: unknown method(s) {', '.join(unknown)}; available: {', '.join(METHODS)}", file=sys.stderr)
        return 2
    tasks = task_names(args.tasks, list(PAPER_TASK_ORDER))
    if tasks is None:
        return 2
    budget = args.budget or default_budget(args.profile)
    evaluate(methods, tasks, [int(g) for g in args.goals.split(",")], [int(s) for s in args.seeds.split(",")],
             budget, args.profile, args.samples, out, args.workers,
             None if args.arch == "auto" else args.arch, ray=args.ray, ray_gpus=args.ray_gpus,
             together=args.together)
    print((out / "table.md").read_text())
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dcubed", description=(
        "D-Cubed for a LEAP hand: latent-diffusion trajectory optimisation of dexterous deformable manipulation "
        "against a batched MPM simulator."))
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("render", help="roll out actions in the simulator and write an MP4/GIF",
                       description=cmd_render.__doc__ + " Without --actions the scene's scripted demonstration runs.")
    p.add_argument("--scene", default="fold-demo", help="scene to simulate (default: fold-demo)")
    p.add_argument("--actions", help=".npy action sequence shaped (T, A) or (1, T, A), values in [-1, 1]")
    p.add_argument("--steps", type=int, default=150, help="length of the scripted demonstration (default: 150)")
    p.add_argument("--out", default="runs/render/fold-demo.mp4", help="output .mp4 or .gif (default: %(default)s)")
    p.add_argument("--views", default="side,front", help="comma-separated cameras: front, side, top")
    p.add_argument("--every", type=int, default=3, help="render every k-th env step (default: 3)")
    p.add_argument("--fps", type=int, default=15)
    p.add_argument("--particle-factor", type=float, default=1.0,
                   help="multiply the profile's particle count (default: 1.0)")
    _add_common(p)
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("goals", help="regenerate the tasks' goals from their demonstrations (+ contact sheet)",
                       description=cmd_goals.__doc__)
    p.add_argument("--tasks", help="comma-separated task names (default: all six)")
    p.add_argument("--sheet", help="contact sheet path (default: docs/tasks_<profile>.png)")
    p.add_argument("--no-sheet", action="store_true", help="do not draw the contact sheet")
    _add_common(p)
    p.set_defaults(func=cmd_goals)
    goals_sub = p.add_subparsers(dest="goals_command", metavar="{import,list}",
                                 help="(without one: regenerate the shipped goals)")
    q = goals_sub.add_parser("import", help="a goal of your own from a mesh or point cloud file",
                             description=cmd_goals_user.__doc__)
    q.add_argument("file", help="a mesh (.ply, .obj, .stl: sampled through its volume) or a cloud (.npy, .ply)")
    q.add_argument("--task", required=True, help="the task it is a goal of")
    q.add_argument("--name", required=True, help="the goal's name (letters, digits, _ - .)")
    q.add_argument("--scale", type=float, default=1.0, help="scale about the shape's centroid (default 1: the "
                                                            "file is in sim units)")
    q.add_argument("--offset", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("X", "Y", "Z"),
                   help="added after placing (sim units)")
    q.add_argument("--as-is", action="store_true", help="keep the file's coordinates (already in the task frame) "
                                                        "instead of centring on the task's start shape")
    _add_common(q)
    q.set_defaults(func=cmd_goals_user)
    q = goals_sub.add_parser("list", help="the imported goals", description=cmd_goals_user.__doc__)
    q.add_argument("--task", help="only this task's")
    q.set_defaults(func=cmd_goals_user)

    p = sub.add_parser("train", help="train the skill VAE, the latent diffusion model, or the raw-action one",
                       description="Train the skill VAE, the LDM over skill latents, or the diffusion model over raw "
                                   "actions (raw-ldm: the 'without skills' ablation) on the play dataset (progress "
                                   "bar, loss curve PNG, resumable checkpoints).")
    from .skills.train import add_arguments, run_args

    add_arguments(p)
    p.set_defaults(func=run_args)

    from .skills import play_cli

    p = sub.add_parser("play", help="make the play dataset file (the skills' training data) or describe one",
                       description=play_cli.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    play_cli.add_arguments(p)
    p.set_defaults(func=play_cli.run_args)

    p = sub.add_parser("demo", help="the main job: plan, execute on the simulated hand, record",
                       description=cmd_demo.__doc__)
    p.add_argument("--task", default="folding", help="task name (default: folding)")
    p.add_argument("--goal", type=int, default=0, help="goal index (default: 0)")
    p.add_argument("--method", default="dcubed", help="dcubed (default), an ablation, a baseline or hold_still")
    p.add_argument("--budget", type=int, default=0, help="simulator rollouts; 0 = the profile's default")
    p.add_argument("--samples", type=int, default=0, help="D-Cubed candidates per step; 0 = the profile's default")
    p.add_argument("--base", choices=["free", "fixed"], default="free",
                   help="free (default): the task's action space, wrist included (a LEAP hand executes the fingers "
                        "only); fixed: plan with the wrist held, so the hand executes all of the plan (single-hand "
                        "tasks)")
    p.add_argument("--plan-timeout", type=float, default=0.0, metavar="S",
                   help="fail when no trajectory has come S seconds after the start (default 0: a deadline derived "
                        "from the budget, deadline_base_s + deadline_per_rollout_s x rollouts of config/planner.yaml; "
                        "quick dcubed: 300 + 15 x 89 s)")
    p.add_argument("--path-tolerance", type=float, default=0.0, metavar="RAD",
                   help="fail the execution when a joint is further than RAD from the plan (default 0: no limit)")
    p.add_argument("--out", default="runs", help="parent folder of the run folder (default: runs)")
    _add_common(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("replay", help="replay a recorded MCAP run in the simulator and render it",
                       description=cmd_replay.__doc__ + " (To republish a log on ROS topics: the `replay` node.)")
    p.add_argument("log", help="an MCAP file (or a run folder of rotated files) written by the recorder")
    p.add_argument("--render", required=True, help="output video (.mp4 or .gif); the plot goes beside it")
    p.add_argument("--task", help="task to simulate (default: the log's run metadata)")
    p.add_argument("--every", type=int, default=3)
    p.add_argument("--fps", type=int, default=15)
    _add_common(p)
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("log", help="describe an MCAP log (info) or rewrite one cut off by a crash (recover)",
                       description=cmd_log.__doc__)
    log_sub = p.add_subparsers(dest="log_command", required=True)
    q = log_sub.add_parser("info", help="topics, types, counts, duration, and whether the log was cut off")
    q.add_argument("path", help="an MCAP file or a folder of them (a run's log folder)")
    q = log_sub.add_parser("recover", help="rewrite a cut-off log into a complete MCAP (the input is not touched)")
    q.add_argument("input", help="the cut-off .mcap")
    q.add_argument("output", nargs="?", help="where to write it (default: <input stem>.recovered.mcap beside it)")
    q.add_argument("--force", action="store_true", help="rewrite a log that is already complete too")
    p.set_defaults(func=cmd_log)

    p = sub.add_parser("eval", help="evaluate methods x tasks x goals x seeds (resumable, JSON lines, table, report)",
                       description=cmd_eval.__doc__)
    p.add_argument("--methods", default="dcubed", help="comma-separated methods (default: dcubed): dcubed, its ablations "
                   "dcubed_raw (no skills), dcubed_grad (extra gradient guidance) and dcubed_strided (the old "
                   "strided sampler), and the baselines mppi, "
                   "skill_mppi, diffusion_es, ldm_guidance, grad_opt; hold_still is the reference of no motion "
                   "(what the dough does by itself, one rollout)")
    p.add_argument("--tasks", default="all", help="comma-separated tasks or 'all' (default)")
    p.add_argument("--goals", default="0,1", help="goal indices (default: 0,1)")
    p.add_argument("--seeds", default="0,1", help="seeds (default: 0,1)")
    p.add_argument("--budget", type=int, default=0,
                   help="simulator rollouts per run, equal for every method (default 0: D-Cubed's budget in the "
                        "profile: quick 90 (default_budget), paper 50 x 17 - 1 = 849 (eval_steps x samples plus "
                        "one per mean rolled out, none for clean latents))")
    p.add_argument("--samples", type=int, default=0,
                   help="candidates per batch for every method (0 = each method's profile default)")
    p.add_argument("--workers", type=int, default=1,
                   help="local processes running in parallel, or the CPUs of a `--ray local` instance (default: 1)")
    p.add_argument("--together", type=int, default=4, metavar="N",
                   help="grad_opt and ldm_guidance runs of one task go side by side in one batched simulation, N at a "
                        "time: each gives the run it gives alone, in less time per run (at 4: grad_opt about half, "
                        "ldm_guidance about 0.7; default: 4; 1: each alone)")
    p.add_argument("--ray", metavar="ADDRESS",
                   help="run each run as a Ray remote task instead: 'auto' (the cluster of `ray start`), 'local' (a "
                        "fresh local instance) or ray://host:port; results are recorded as they complete, as locally")
    p.add_argument("--ray-gpus", type=float, default=0.0,
                   help="GPUs each Ray task asks for (e.g. 1 or 0.5 with --profile paper; default: 0)")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: redraw table.md and the report (report.md, iqm.png, ablation_*.png, "
                        "improvement_steps.png) from --out/results.jsonl")
    p.add_argument("--sheet", action="store_true",
                   help="run nothing: draw the results sheet (sheet.png, sheet.md) from --out: per task the start, "
                        "the goal, D-Cubed's final shape and the best baseline's at --budget (default: the largest "
                        "in the results), each plan rolled out once more")
    p.add_argument("--out", default="docs/eval",
                   help="folder of results.jsonl, table.md and the report (default: docs/eval)")
    _add_common(p)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("sheet", help="draw the contact sheet of the shipped goals", description=cmd_sheet.__doc__)
    p.add_argument("--out", help="image path (default: docs/tasks_<profile>.png)")
    _add_common(p)
    p.set_defaults(func=cmd_sheet)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
