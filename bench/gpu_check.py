"""The prepared GPU check: paper scale on one CUDA device in under ten minutes, every figure in one JSON file and
one Markdown table. Made and dry-run on the CPU (test/test_gpu_check.py) so that scarce GPU minutes go to
measuring, not debugging. `bench/gpu_check.sh` is the entry point on a GPU machine (it installs Taichi and the
other carried wheels first); this file is what it runs.

    python3 bench/gpu_check.py OUT_DIR [--arch cuda] [--total-s 540] [--task folding]
    python3 bench/gpu_check.py OUT_DIR --arch cpu --tiny         # the CPU dry run: tiny sizes, same stages

Stages, each in a process of its own under a deadline (the stage is killed when it runs past it; the failure
and the tail of its log go into the JSON and the next stage runs):

  env     Python, the modules the stages need (missing ones named), GPU (nvidia-smi), Taichi's arch and pool
  bench   bench/bench_sim.py --arch A: quick and paper, B = 1, 8, 32, 64 (env steps/s, particle-substeps/s)
  goals   the paper-profile goals of one task (its 5 scripted demos as one B = 5 batch), saved under OUT_DIR,
          and their distance to the shipped quick goals (the two profiles should make the same shapes)
  dcubed  D-Cubed on that task's goal 0 through make_plan at the paper profile's settings (B = 16 candidates,
          the paper simulator) except two, both stated in the output: the skills are the shipped *quick*
          checkpoints (no paper-size skills exist yet; actions mean the same motion in both profiles), and the
          number of evaluations K is what fits the stage's deadline, measured from one timed rollout first
          (the paper's K = 50, 849 rollouts, is used when it fits). A stop before the deadline keeps the best.
  tests   the simulator and optimiser test files, each in its own pytest process, with every simulator forced
          onto the arch (DCUBED_ARCH_OVERRIDE; the tests are written for the CPU, so what fails on CUDA is a
          finding); counts and the first failures

`--tiny` (the dry run) puts a copy of config/ with a tiny paper and quick profile (16^3 grid, a few hundred
particles, 4 substeps, 1 candidate) in OUT_DIR/config and points DCUBED_CONFIG_DIR at it for the sim stages.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import signal
import subprocess
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STAGES = ("env", "bench", "goals", "dcubed", "tests")
# nominal deadlines (s), within --total-s: together 540 s, leaving a GPU session's 10-minute command room for the
# wheel install and the start
DEADLINES = {"env": 45, "bench": 150, "goals": 60, "dcubed": 170, "tests": 115}
# by priority: a file that ends early leaves its share to the later ones
TEST_FILES = ("test/test_sim_physics.py", "test/test_tasks.py", "test/test_dcubed.py",
              "test/test_sim_gradients.py", "test/test_baselines.py")
REQUIRED = ("numpy", "yaml", "dill", "colorama", "taichi", "torch", "geomloss")  # what the sim stages import
OPTIONAL = ("pytest", "cv2", "matplotlib", "scipy")  # the tests stage; some test files
TINY_SIM = {"n_grid": 16, "substeps": 4, "dt": 5.0e-4}  # one env step stays 2 ms of simulated time


# ----------------------------------------------------------------------------------------------- orchestration

def write_tiny_config(out: Path) -> Path:
    """A copy of config/ whose quick and paper profiles are tiny (the dry run's sizes)."""
    import yaml

    src = Path(os.environ.get("DCUBED_CONFIG_DIR") or ROOT / "config")
    dst = out / "config"
    dst.mkdir(parents=True, exist_ok=True)
    for f in src.glob("*.yaml"):
        shutil.copy(f, dst / f.name)
    prof = yaml.safe_load((src / "profiles.yaml").read_text())
    for name in ("quick", "paper"):  # the same sizes in both: one compilation of each batch size serves both
        prof[name]["sim"].update(TINY_SIM, particles=300)
    prof["paper"]["optim"]["dcubed"].update(samples=1, eval_steps=2)
    (dst / "profiles.yaml").write_text(yaml.safe_dump(prof, sort_keys=False))
    return dst


def run_stage(name: str, cmd: list[str], deadline_s: float, log: Path, env: dict) -> dict:
    """Run cmd in a new process group under a deadline; kill the group when it runs past it."""
    start = time.monotonic()
    with open(log, "ab") as f:
        f.write(f"\n$ {' '.join(cmd)}  (deadline {deadline_s:.0f} s)\n".encode())
        f.flush()
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            rc = proc.wait(timeout=max(1.0, deadline_s))
            timed_out = False
        except subprocess.TimeoutExpired:
            timed_out = True
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            rc = proc.returncode
    return {"rc": rc, "timed_out": timed_out, "wall_s": round(time.monotonic() - start, 2)}


def log_tail(log: Path, n: int = 2000) -> str:
    try:
        return log.read_text(errors="replace")[-n:]
    except OSError:
        return ""


def orchestrate(args) -> int:
    out = Path(args.out).resolve()
    (out / "stages").mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env["PYTHONUNBUFFERED"] = "1"
    sim_env = dict(env)
    if args.tiny:
        sim_env["DCUBED_CONFIG_DIR"] = str(write_tiny_config(out))
    stages = [s for s in STAGES if s not in set(filter(None, args.skip.split(",")))]
    t0 = time.monotonic()
    results = {"meta": {"arch_asked": args.arch, "tiny": args.tiny, "task": args.task, "total_s": args.total_s,
                        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                        "host": platform.node(), "python": platform.python_version(),
                        "command": " ".join(sys.argv), "out": str(out),
                        "notes": ["dcubed: no paper-size skill checkpoints exist, so the shipped quick skills drive "
                                  "the paper simulator (actions mean the same motion in both profiles)",
                                  "dcubed: K (evaluations) is what fits the stage's deadline; see its budget_note",
                                  "tests: written for the CPU, run with every simulator forced onto the arch "
                                  "(DCUBED_ARCH_OVERRIDE); CUDA's parallel scatter is not bit-reproducible"]},
               "stages": {}}
    save_results(out, results)
    slack = 0.0  # what earlier stages left of their deadlines: D-Cubed gets it (more evaluations fit)
    for i, name in enumerate(stages):
        left = args.total_s - (time.monotonic() - t0)
        later = sum(min(30, DEADLINES[s]) for s in stages[i + 1:])  # keep a little for every later stage
        nominal = DEADLINES[name] * args.deadline_scale
        deadline = min(nominal + (slack if name == "dcubed" else 0.0), left - later)
        if deadline < 5:
            results["stages"][name] = {"status": "skipped", "error": f"no time left ({left:.0f} s of --total-s)"}
            save_results(out, results)
            continue
        print(f"[gpu_check] {name}: deadline {deadline:.0f} s", flush=True)
        log = out / "logs" / f"{name}.log"
        if name == "tests":
            rec = run_tests(args, out, deadline, env)
        else:
            stage_json = out / "stages" / f"{name}.json"
            stage_json.unlink(missing_ok=True)
            cmd = [sys.executable, str(Path(__file__).resolve()), str(out), "--stage", name, "--arch", args.arch,
                   "--task", args.task, "--deadline-s", str(deadline)] + (["--tiny"] if args.tiny else []) \
                + (["--bench-batches", args.bench_batches] if args.bench_batches else [])
            rec = run_stage(name, cmd, deadline, log, env if name == "env" else sim_env)
            rec.update(read_json(stage_json))
            if rec["timed_out"]:
                rec["status"] = "timeout"
                rec["error"] = f"ran past its deadline of {deadline:.0f} s\n" + log_tail(log)
            elif rec["rc"] != 0 or rec.get("status") != "ok":
                rec["status"] = "failed"
                rec.setdefault("error", log_tail(log))
        rec["deadline_s"] = round(deadline, 1)
        slack = 0.0 if name == "dcubed" else slack + max(0.0, nominal - rec.get("wall_s", nominal))
        results["stages"][name] = rec
        print(f"[gpu_check] {name}: {rec['status']} in {rec.get('wall_s', 0):.1f} s", flush=True)
        save_results(out, results)
    results["meta"]["wall_s"] = round(time.monotonic() - t0, 1)
    save_results(out, results)
    ok = all(r.get("status") == "ok" for r in results["stages"].values())
    print(f"[gpu_check] {'all stages ok' if ok else 'some stages failed'}: {out / 'results.json'}, "
          f"{out / 'results.md'} ({results['meta']['wall_s']} s)", flush=True)
    return 0 if ok else 1


def read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def run_tests(args, out: Path, deadline: float, env: dict) -> dict:
    """Each test file in its own pytest process (as tools/run_tests.sh), simulators forced onto --arch."""
    import xml.etree.ElementTree as ET

    start = time.monotonic()
    env = dict(env, DCUBED_ARCH_OVERRIDE=args.arch)
    files = [t for t in args.tests.split(",") if t]
    rec = {"status": "ok", "arch_forced": args.arch, "files": {}}
    try:
        import pytest  # noqa: F401
    except ImportError:
        return {"status": "failed", "error": "pytest is not importable: carry its wheels (pytest, pluggy, "
                                             "iniconfig, packaging)", "wall_s": 0.0}
    for i, spec in enumerate(files):
        left = deadline - (time.monotonic() - start)
        per_file = left / (len(files) - i)  # an even share of what is left
        name = Path(spec.split("::")[0]).stem
        if per_file < 5:
            rec["files"][spec] = {"status": "skipped", "error": "no time left in the stage"}
            rec["status"] = "failed"
            continue
        xml = out / "logs" / f"{name}.xml"
        xml.unlink(missing_ok=True)
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:randomly",
               f"--junitxml={xml}", spec]
        r = run_stage(f"tests:{name}", cmd, per_file, out / "logs" / f"tests_{name}.log", env)
        r["deadline_s"] = round(per_file, 1)
        try:
            suite = ET.parse(xml).getroot()
            suite = suite if suite.tag == "testsuite" else suite.find("testsuite")
            for k in ("tests", "failures", "errors", "skipped"):
                r[k] = int(suite.get(k, 0))
            r["failed"] = []
            for case in suite.iter("testcase"):
                bad = case.find("failure")
                bad = bad if bad is not None else case.find("error")
                if bad is not None:
                    r["failed"].append(f"{case.get('name')}: {(bad.get('message') or '')[:300]}")
            r["passed"] = r["tests"] - r["failures"] - r["errors"] - r["skipped"]
        except (OSError, ET.ParseError, AttributeError):  # cut off (no XML): count pytest's progress dots
            text = log_tail(out / "logs" / f"tests_{name}.log", 200_000)
            r.update(progress_counts(text))
            r["error"] = text[-1500:]
        r["status"] = "timeout" if r["timed_out"] else ("ok" if r["rc"] == 0 else "failed")
        if r["status"] != "ok":
            rec["status"] = "failed"
        rec["files"][spec] = r
    rec["wall_s"] = round(time.monotonic() - start, 2)
    totals = {k: sum(f.get(k, 0) for f in rec["files"].values()) for k in ("tests", "passed", "failures", "errors")}
    rec["totals"] = totals
    return rec


PROGRESS_LINE = re.compile(r"^(?:\S+\.py )?([.FEsxX]+)\s*(?:\[\s*\d+%\])?$")


def progress_counts(text: str) -> dict:
    """Passed/failed/errors/skipped so far from `pytest -q`'s progress characters (a run cut off before its XML)."""
    marks = "".join(m.group(1) for line in text.splitlines() if (m := PROGRESS_LINE.match(line.strip())))
    n = {"passed": marks.count("."), "failures": marks.count("F"), "errors": marks.count("E"),
         "skipped": marks.count("s") + marks.count("x") + marks.count("X")}
    return dict(n, tests=sum(n.values()), cut_off=True)


# ----------------------------------------------------------------------------------------------- the report

def save_results(out: Path, results: dict):
    tmp = out / "results.json.tmp"
    tmp.write_text(json.dumps(results, indent=1, default=str))
    os.replace(tmp, out / "results.json")
    (out / "results.md").write_text(markdown(results))


def fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v).replace("|", "/").replace("\n", " ")


def figure_rows(name: str, rec: dict):
    """(figure, value) rows of one stage for the Markdown table."""
    rows = [("status", rec.get("status")), ("wall s / deadline s", f"{fmt(rec.get('wall_s', 0))} / "
                                                                  f"{fmt(rec.get('deadline_s', '-'))}")]
    if rec.get("status") not in ("ok", None) and rec.get("error"):
        rows.append(("error", rec["error"].strip().splitlines()[-1][:200] if rec["error"].strip() else ""))
    figs = rec.get("figures", {})
    if name == "bench":
        for r in rec.get("rows", []):
            if "B" in r:
                rows.append((f"{r['profile']} {r['arch']} B={r['B']} N={r['particles']} {r['grid']}^3 x "
                             f"{r['substeps']} substeps",
                             f"{r['s_per_env_step'] * 1e3:.1f} ms/env step, {r['env_steps_per_s']:.1f} env-steps/s, "
                             f"{r['particle_substeps_per_s'] / 1e6:.2f} M particle-substeps/s"))
            else:
                rows += [(f"{r['profile']} {k}", fmt(v)) for k, v in r.items() if k != "profile"]
    elif name == "tests":
        for spec, r in rec.get("files", {}).items():
            rows.append((spec, f"{r.get('status')}: {r.get('passed', '?')}/{r.get('tests', '?')} passed in "
                               f"{fmt(r.get('wall_s', 0))} s" + (f"; {'; '.join(r['failed'][:3])}"
                                                                  if r.get("failed") else "")))
    for k, v in figs.items():
        if isinstance(v, dict):
            rows += [(f"{k}: {kk}", fmt(vv)) for kk, vv in v.items()]
        elif isinstance(v, list):
            rows.append((k, ", ".join(fmt(x) for x in v)))
        else:
            rows.append((k, fmt(v)))
    return rows


def markdown(results: dict) -> str:
    m = results["meta"]
    lines = [f"# GPU check ({'dry run, tiny sizes, ' if m.get('tiny') else ''}arch asked: {m['arch_asked']})", "",
             f"{m['started_utc']} on {m['host']}, Python {m['python']}, total {m.get('wall_s', '...')} s of "
             f"{m['total_s']} s; every figure is also in results.json.", ""] + \
            [f"- {n}" for n in m.get("notes", [])] + ["",
             "| stage | figure | value |", "|---|---|---|"]
    for name, rec in results["stages"].items():
        for fig, val in figure_rows(name, rec):
            lines.append(f"| {name} | {fmt(fig)} | {fmt(val)} |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------- the stages

def third_party_modules() -> list[str]:
    """Top-level third-party modules imported so far (what the GPU machine must have)."""
    std = set(sys.stdlib_module_names)
    return sorted({n.split(".")[0] for n in list(sys.modules)} - std - {"dcubed_ros", "__main__", "_distutils_hack"}
                  - {n for n in {n.split(".")[0] for n in list(sys.modules)} if n.startswith("_")})


def stage_env(args, out: Path) -> dict:
    import importlib
    import importlib.util

    figs = {"python": sys.version.split()[0], "executable": sys.executable}
    missing, versions = [], {}
    for name in REQUIRED:  # imported: a broken install counts as missing, with its reason
        try:
            mod = importlib.import_module(name)
            versions[name] = str(getattr(mod, "__version__", "?"))
        except Exception as e:  # noqa: BLE001
            missing.append(f"{name} ({type(e).__name__}: {str(e)[:80]})")
    for name in OPTIONAL:  # only looked for (importing cv2, matplotlib, scipy costs seconds)
        if importlib.util.find_spec(name) is None:
            missing.append(f"{name} (not found)")
        else:
            versions[name] = "found"
    required_missing = [m for m in missing if m.split()[0] in REQUIRED]
    figs["versions"] = versions
    figs["missing"] = missing or ["none"]
    if shutil.which("nvidia-smi"):
        try:
            q = subprocess.run(["nvidia-smi", "--query-gpu=name,memory.total,memory.used,driver_version",
                                "--format=csv,noheader"], capture_output=True, text=True, timeout=20)
            figs["gpu"] = q.stdout.strip() or q.stderr.strip()
        except subprocess.TimeoutExpired:
            figs["gpu"] = "nvidia-smi did not answer in 20 s"
    else:
        figs["gpu"] = "no nvidia-smi"
    try:
        import torch

        figs["torch_cuda"] = bool(torch.cuda.is_available())
    except ImportError:
        figs["torch_cuda"] = "no torch"
    if required_missing and any(m.startswith("taichi") for m in required_missing):
        return {"status": "failed", "figures": figs,
                "error": "missing modules the stages need (carry their wheels): " + ", ".join(required_missing)}
    from dcubed_ros.sim import backend

    total = backend.cuda_total_memory()
    figs["cuda_device_memory_gb"] = round(total / (1 << 30), 2) if total else "none"
    used = backend.init(args.arch)
    figs["taichi_arch"] = used
    pool = backend.device_pool_bytes()
    figs["taichi_cuda_pool_gb"] = round(pool / (1 << 30), 2) if pool else "n/a (cpu)"
    figs["scatter"] = "serial, plain adds" if backend.serial_scatter() else "parallel, float atomics"
    rec = {"status": "ok" if (used == args.arch or args.arch == "auto") and not required_missing else "failed",
           "figures": figs}
    if required_missing:
        rec["error"] = "missing modules the stages need (carry their wheels): " + ", ".join(required_missing)
    return rec


BENCH_LINE = re.compile(r"^(\w+)\s+(\w+)\s+B=\s*(\d+)\s+N=\s*(\d+)\s+grid=(\d+)\^3\s+substeps=(\d+):\s+([\d.]+) ms")


def bench_rows_from_output(text: str) -> list[dict]:
    """The rows bench_sim.py printed (what is left of a run cut off before it wrote its JSON)."""
    rows = []
    for line in text.splitlines():
        if m := BENCH_LINE.match(line.strip()):
            profile, arch, B, n, grid, substeps, ms = m.groups()
            sec = float(ms) / 1e3
            rows.append(dict(profile=profile, arch=arch, B=int(B), particles=int(n), grid=int(grid),
                             substeps=int(substeps), s_per_env_step=sec, env_steps_per_s=int(B) / sec,
                             particle_substeps_per_s=int(B) * int(n) * int(substeps) / sec))
    return rows


def stage_bench(args, out: Path) -> dict:
    """bench_sim.py, quick and paper, under what is left of the deadline; a run cut off keeps the rows it printed."""
    batches = args.bench_batches or ("1,2" if args.tiny else "1,8,32,64")
    start = time.monotonic()
    rows_path = out / "stages" / "bench_rows.json"
    rows_path.unlink(missing_ok=True)
    cmd = [sys.executable, str(ROOT / "bench" / "bench_sim.py"), "--arch", args.arch, "--profiles", "quick,paper",
           "--batches", batches, "--json", str(rows_path)] + (["--steps", "2"] if args.tiny else [])
    share = max(2.0, args.deadline_s - 3)
    try:
        r = subprocess.run(cmd, cwd=ROOT, timeout=share, capture_output=True, text=True)
        text, rc = r.stdout + r.stderr, r.returncode
    except subprocess.TimeoutExpired as e:  # its output so far comes as bytes
        text, rc = (e.stdout or b"").decode(errors="replace") + (e.stderr or b"").decode(errors="replace"), "timeout"
    sys.stdout.write(text)
    rows = read_json(rows_path) or bench_rows_from_output(text)
    rec = {"status": "ok" if rc == 0 and rows else "failed", "rows": rows,
           "figures": {"bench_wall_s": round(time.monotonic() - start, 1), "batches": batches}}
    if rc != 0:
        what = f"ran past {share:.0f} s" if rc == "timeout" else f"exited with {rc}"
        rec["error"] = (f"bench_sim.py {what}: {sum('B' in r for r in rows)} of {2 * len(batches.split(','))} "
                        f"(profile, B) measured\n{text[-1500:]}")
    return rec


def goal_dir(out: Path) -> Path:
    return out / "goals"


def stage_goals(args, out: Path) -> dict:
    import numpy as np
    from dcubed_ros.sim import goals

    quick = goals.load(args.task, "quick")  # the shipped goals, read before the store moves to OUT_DIR
    goals.DATA_DIR = goal_dir(out)  # never the package's own data: these goals are the check's
    start = time.monotonic()
    data = goals.generate(args.task, "paper", arch=args.arch)
    sim_s = time.monotonic() - start
    path = goals.save(args.task, "paper", data)
    g = data["goals"]
    finite = bool(np.all(np.isfinite(g)))
    steps, B = data["actions"].shape[1], len(g)
    figs = {"task": args.task, "goals": B, "particles": g.shape[1], "grid": data["n_grid"],
            "substeps": data["substeps"], "env_steps": steps, "generate_s": round(sim_s, 2),
            "env_steps_per_s_all_B": round(B * steps / sim_s, 1), "finite": finite, "file": str(path),
            "height_p95": [round(float(np.percentile(x[:, 1], 95)), 4) for x in g]}
    # do the two profiles make the same shapes? in-loop Sinkhorn (512 points, blur 1e-2) to the quick goals
    from dcubed_ros.optim.cost import ShapeCost

    dist = []
    for i in range(B):
        cost = ShapeCost(quick["goals"][i], g.shape[1], "paper")
        dist.append(round(float(cost.in_loop(g[i])[0]), 5))
    figs["in_loop_distance_to_quick_goal"] = dist
    spread = [round(float(ShapeCost(quick["goals"][i], quick["goals"].shape[1], "quick").in_loop(
        quick["goals"][(i + 1) % B])[0]), 5) for i in range(B)]
    figs["quick_goal_i_to_goal_i+1 (scale)"] = spread
    figs["modules"] = third_party_modules()
    return {"status": "ok" if finite else "failed", "figures": figs}


def stage_dcubed(args, out: Path) -> dict:
    t_start = time.monotonic()
    deadline = t_start + args.deadline_s
    if not (goal_dir(out) / "paper" / f"{args.task}.npz").is_file():
        return {"status": "failed", "error": "no paper goals: the goals stage did not save them"}
    import numpy as np
    from dcubed_ros.optim.dcubed import DCubedConfig
    from dcubed_ros.optim.planning import PlanRequest, make_plan, optimiser_settings
    from dcubed_ros.optim.problem import Problem
    from dcubed_ros.sim import goals
    from dcubed_ros.skills.pretrained import load_skills

    goals.DATA_DIR = goal_dir(out)
    assert goals.goal_path(args.task, "paper") == goal_dir(out) / "paper" / f"{args.task}.npz"
    skills = load_skills("quick")
    paper = DCubedConfig(**optimiser_settings("dcubed", "paper"))
    B = paper.samples
    figs = {"task": args.task, "goal": 0, "samples_B": B, "paper_eval_steps_K": paper.eval_steps,
            "paper_budget_rollouts": paper.budget(),
            "skills": "the shipped quick checkpoints (no paper-size skills exist; an action sequence means the "
                      "same motion in both profiles)"}
    progress_path = out / "stages" / "dcubed_progress.jsonl"
    progress_path.unlink(missing_ok=True)

    # calibration: one B-candidate rollout with compilation, one without; the metric once
    t = time.monotonic()
    prob = Problem(args.task, 0, "paper", n_envs=B, arch=args.arch)
    zeros = np.zeros((B, prob.horizon, prob.action_dim))
    t_build = time.monotonic() - t
    t = time.monotonic()
    prob.evaluate(zeros)
    t_first = time.monotonic() - t
    t = time.monotonic()
    prob.evaluate(zeros)
    t_roll = time.monotonic() - t
    t = time.monotonic()
    d0 = prob.d0
    t_metric = time.monotonic() - t
    prob.close()
    t_compile = max(0.0, t_first - t_roll) + t_build
    figs.update(calibration_build_s=round(t_build, 2), calibration_first_rollout_s=round(t_first, 2),
                calibration_rollout_s=round(t_roll, 3), metric_s=round(t_metric, 2), d0=d0,
                rollouts_per_s_B=round(B / t_roll, 2))
    # what make_plan costs besides the evaluations: two problems (B and the mean's B = 1) built and compiled, the
    # metric of the start and of the result, a final rollout; each evaluation: B candidates + the mean (B = 1,
    # counted as a full batch: on a GPU a small batch costs about as much), and a 15% margin
    left = deadline - time.monotonic()
    fixed = 2 * t_compile + 2 * t_metric + t_roll + 5.0
    per_eval = 2 * t_roll * 1.15
    K = int(max(1, min(paper.eval_steps, (left - fixed) // per_eval)))
    cfg = DCubedConfig(**optimiser_settings("dcubed", "paper"))
    cfg.eval_steps = K
    budget = cfg.budget()
    figs.update(eval_steps_K=K, budget_rollouts=budget,
                budget_note=("the paper's K and budget" if K == paper.eval_steps else
                             f"K = {K} of the paper's {paper.eval_steps} ({budget} of {paper.budget()} rollouts): "
                             f"what fits a {args.deadline_s:.0f} s stage at {t_roll:.2f} s per B = {B} rollout"))
    stop_at = deadline - (2 * t_metric + t_roll + 5.0)

    def progress(record):
        r = record if isinstance(record, dict) else getattr(record, "__dict__", {})
        with open(progress_path, "a") as f:
            f.write(json.dumps({k: v for k, v in r.items() if isinstance(v, (int, float, str))}) + "\n")

    req = PlanRequest(args.task, 0, "dcubed", "paper", seed=0, budget=budget, arch=args.arch, samples=B)
    t = time.monotonic()
    plan = make_plan(req, progress=progress, should_stop=lambda: time.monotonic() > stop_at, skills=skills)
    figs.update(plan_s=round(time.monotonic() - t, 1), evaluations=plan.evaluations, cancelled=plan.cancelled,
                in_loop_cost=plan.cost, plan_d0=plan.d0, final_distance=plan.final_distance,
                normalised_improvement=plan.improvement, steps_done=len(plan.history))
    if plan.history:
        first = plan.history[0]
        figs["first_step_s"] = round(float(first.get("elapsed_s", 0.0)), 2)
        steps = [h.get("elapsed_s", 0.0) for h in plan.history]
        if len(steps) > 1:
            figs["s_per_evaluation_step"] = round((steps[-1] - steps[0]) / (len(steps) - 1), 3)
        figs["best_cost_per_step"] = [round(float(h.get("best_cost", float("nan"))), 5) for h in plan.history]
    figs["modules"] = third_party_modules()
    np.save(out / "stages" / "dcubed_actions.npy", plan.actions.astype(np.float32))
    return {"status": "ok" if np.isfinite(plan.final_distance) else "failed", "figures": figs}


def run_one_stage(args) -> int:
    out = Path(args.out).resolve()
    path = out / "stages" / f"{args.stage}.json"
    fn = {"env": stage_env, "bench": stage_bench, "goals": stage_goals, "dcubed": stage_dcubed}[args.stage]
    try:
        rec = fn(args, out)
    except Exception as e:  # noqa: BLE001 -- recorded for the report, then the next stage runs
        rec = {"status": "failed", "error": f"{type(e).__name__}: {e}\n{traceback.format_exc()[-1500:]}"}
    path.write_text(json.dumps(rec, indent=1, default=str))
    return 0 if rec.get("status") == "ok" else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="folder for results.json, results.md, logs/ and the stages' files")
    ap.add_argument("--arch", default="cuda", choices=("cuda", "cpu", "auto"))
    ap.add_argument("--tiny", action="store_true", help="the dry run's tiny profiles (see the module doc)")
    ap.add_argument("--task", default="folding")
    ap.add_argument("--total-s", type=float, default=540.0, help="all stages together (default 540)")
    ap.add_argument("--deadline-scale", type=float, default=1.0, help="scales every stage's nominal deadline")
    ap.add_argument("--skip", default="", help="stages to leave out, comma-separated: " + ",".join(STAGES))
    ap.add_argument("--bench-batches", default="", help="B of the bench stage (default 1,8,32,64; tiny: 1,2)")
    ap.add_argument("--tests", default=",".join(TEST_FILES), help="test files or node ids, comma-separated")
    ap.add_argument("--stage", choices=STAGES[:-1], help=argparse.SUPPRESS)  # internal: run one stage
    ap.add_argument("--deadline-s", type=float, default=60.0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.stage:
        return run_one_stage(args)
    return orchestrate(args)


if __name__ == "__main__":
    sys.exit(main())
