"""The evaluation report: figures and a Markdown summary drawn from the result rows of `results.jsonl`.

    write_report(load_results("docs/eval/results.jsonl"), "docs/eval")   # or: dcubed eval --report-only

What it writes into the output folder, one file per idea:

- `iqm.png` and `report.md`: the interquartile mean (IQM) of the normalised improvement per method with 95%
  stratified-bootstrap confidence intervals (rliable). With a handful of runs per task a mean +- std table
  hides how little the runs support; the IQM ignores the outlying quarter at each end and the CI says how far
  the aggregate could move under other seeds.
- `report.md` also compares D-Cubed with each gradient-free baseline task by task on the runs both have (the
  same goal and seed): the mean paired difference, its bootstrap CI, and "ahead" only where the CI is above 0.
- `ablation_samples.png`: D-Cubed's improvement against the number of candidates per reverse step.
- `ablation_skills.png`: D-Cubed (latent skills) against `dcubed_raw` (diffusion over raw actions).
- `ablation_grad.png`: D-Cubed against `dcubed_grad` (with extra gradient guidance).
- `improvement_steps.png`: improvement of the best-so-far in-loop cost over the optimisation steps of the
  diffusion methods (the paper's appendix figure).

Each ablation is drawn only when the rows it needs exist; report.md says which were left out and why.
A method run in several settings (profile, budget, samples) gets one label per setting, so that runs at
different budgets are never pooled.
"""
from __future__ import annotations

from collections import defaultdict
from functools import lru_cache
from pathlib import Path

import numpy as np

from .evaluate import PAPER_TASK_ORDER

# Methods in the order figures and tables list them; others follow alphabetically.
METHOD_ORDER = ("dcubed", "dcubed_raw", "dcubed_grad", "dcubed_strided", "diffusion_es", "ldm_guidance", "skill_mppi",
                "mppi", "grad_opt", "hold_still")
DIFFUSION_METHODS = ("dcubed", "dcubed_raw", "dcubed_grad", "dcubed_strided", "diffusion_es", "ldm_guidance")
BASELINES = ("mppi", "skill_mppi", "diffusion_es", "ldm_guidance", "grad_opt")  # the paper's table, less PPO
GRADIENT_FREE = ("mppi", "skill_mppi", "diffusion_es")  # the baselines that, like D-Cubed, only roll out
MIN_CLAIM_RUNS = 6  # paired runs (goals x seeds) a per-task verdict needs before it counts as a claim
SETTING_FIELDS = ("profile", "budget", "samples")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _method_rank(method: str):
    return (METHOD_ORDER.index(method), "") if method in METHOD_ORDER else (len(METHOD_ORDER), method)


def _tasks(rows) -> list[str]:
    """The tasks present, in the paper's order (unknown ones last)."""
    present = {r["task"] for r in rows}
    return [t for t in PAPER_TASK_ORDER if t in present] + sorted(present - set(PAPER_TASK_ORDER))


def _setting(row) -> tuple:
    return tuple(row[f] for f in SETTING_FIELDS)


def _describe(setting: tuple, fields=SETTING_FIELDS) -> str:
    names = dict(zip(SETTING_FIELDS, setting))
    return ", ".join(str(names[f]) if f == "profile" else f"{f} {names[f] or 'default'}" for f in fields)


def labelled(rows) -> dict[str, list[dict]]:
    """Rows per label: the method's name, with the setting that differs added where a method was run in several
    (pooling budgets or sample counts would hide what each bought)."""
    settings = defaultdict(set)
    for r in rows:
        settings[r["method"]].add(_setting(r))
    groups = {}
    for method in sorted(settings, key=_method_rank):
        varying = [f for i, f in enumerate(SETTING_FIELDS) if len({s[i] for s in settings[method]}) > 1]
        for s in sorted(settings[method]):
            label = method if not varying else f"{method} ({_describe(s, varying)})"
            groups[label] = [r for r in rows if r["method"] == method and _setting(r) == s]
    return groups


def score_matrix(rows) -> tuple[np.ndarray, list[str], int]:
    """(runs x tasks) normalised improvements of one label, the layout rliable's stratified bootstrap wants.

    A run is a (seed, goal) pair. The matrix must be rectangular, so a task with more runs than the label's
    others keeps its first ones in evaluation order (seeds outermost); returns the matrix, its tasks, and how
    many runs were left out."""
    by_task = defaultdict(dict)
    for r in rows:
        by_task[r["task"]].setdefault((r["seed"], r["goal"]), float(r["normalised_improvement"]))
    tasks = _tasks(rows)
    n = min(len(by_task[t]) for t in tasks)
    columns = [[v for _, v in sorted(by_task[t].items())][:n] for t in tasks]
    left_out = sum(len(by_task[t]) for t in tasks) - n * len(tasks)
    return np.array(columns, dtype=np.float64).T, tasks, left_out


def iqm_estimates(rows, reps: int = 5000, seed: int = 0) -> list[dict]:
    """IQM of the normalised improvement per label with its 95% stratified-bootstrap CI (percentile method):
    [{label, iqm, lo, hi, runs, tasks, left_out, profile, budget}]."""
    from rliable import library as rly
    from rliable import metrics

    groups = labelled(rows)
    matrices = {label: score_matrix(g) for label, g in groups.items()}
    # rliable's StratifiedBootstrap draws its indices from numpy's global generator (not from random_state):
    # seed it for a report that does not change between redraws, and leave the caller's state as it was.
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        points, cis = rly.get_interval_estimates({k: m for k, (m, _, _) in matrices.items()},
                                                 lambda s: np.array([metrics.aggregate_iqm(s)]), reps=reps)
    finally:
        np.random.set_state(state)
    return [{"label": k, "iqm": float(points[k][0]), "lo": float(cis[k][0, 0]), "hi": float(cis[k][1, 0]),
             "runs": m.shape[0], "tasks": tasks, "left_out": left_out,
             "profile": groups[k][0]["profile"], "budget": groups[k][0]["budget"]}
            for k, (m, tasks, left_out) in matrices.items()]


def iqm_markdown(estimates: list[dict], reps: int) -> str:
    lines = ["## IQM of the normalised improvement", "",
             "| method | IQM | 95% CI | runs x tasks | tasks |", "|---|---|---|---|---|"]
    for e in estimates:
        lines.append(f"| {e['label']} | {e['iqm']:.3f} | [{e['lo']:.3f}, {e['hi']:.3f}] | "
                     f"{e['runs']} x {len(e['tasks'])} | {', '.join(e['tasks'])} |")
    left_out = sum(e["left_out"] for e in estimates)
    lines += ["", "Interquartile mean (the 25% trimmed mean over all runs and tasks, rliable `aggregate_iqm`) with "
              f"95% percentile stratified-bootstrap confidence intervals (runs resampled within each task, {reps} "
              "replications, rliable `get_interval_estimates`). A run is one (goal, seed) pair; a method's tasks "
              "must have equally many, so a task with more keeps its first ones"
              + (f" ({left_out} runs left out here)." if left_out else " (none left out here).")
              + " With one run per task the interval is a single point: it says nothing about other seeds."]
    if len({tuple(e["tasks"]) for e in estimates}) > 1:
        lines += ["", "**The methods here cover different tasks**: compare their IQMs only over the same tasks."]
    return "\n".join(lines) + "\n"


def plot_iqm(estimates: list[dict], path) -> None:
    """IQM per method, its 95% CI as a horizontal error bar (the layout of rliable's interval plots): one panel
    per profile and budget, since IQMs at different budgets are not one comparison. A bar over fewer tasks
    than its panel's others is drawn grey and says so, its IQM being over other tasks."""
    plt = _plt()
    panels = defaultdict(list)
    for e in estimates:
        panels[(e["profile"], e["budget"])].append(e)
    keys = sorted(panels, key=lambda k: (str(k[0]), k[1]))
    heights = [0.42 * len(panels[k]) + 0.9 for k in keys]
    fig, axes = plt.subplots(len(keys), 1, figsize=(7.5, sum(heights) + 0.6), squeeze=False, sharex=True,
                             gridspec_kw={"height_ratios": heights})
    right = max(0.05, max(e["hi"] for e in estimates) * 1.5)  # room for the figures beside the bars
    for ax, key in zip(axes[:, 0], keys):
        group = panels[key]
        tasks = {t for e in group for t in e["tasks"]}
        y, names = np.arange(len(group))[::-1], []
        for yi, e in zip(y, group):
            full = set(e["tasks"]) == tasks
            names.append(e["label"] + ("" if full else f" [{len(e['tasks'])} of {len(tasks)} tasks]"))
            ax.barh(yi, e["iqm"], xerr=[[e["iqm"] - e["lo"]], [e["hi"] - e["iqm"]]], capsize=4, alpha=0.8,
                    color="tab:blue" if full else "0.75")
            runs = f"{e['runs']} run{'s' * (e['runs'] > 1)} x {len(e['tasks'])} tasks"
            ax.text(e["hi"] + 0.01 * right, yi, f"{e['iqm']:.2f}  ({runs})", va="center", fontsize=7)
        ax.set_yticks(y, names, fontsize=8)
        ax.set_title(f"{key[0]} profile, budget {key[1]} rollouts ({len(tasks)} tasks)", fontsize=9)
        ax.grid(axis="x", alpha=0.3)
    axes[-1, 0].set_xlim(0, right)
    axes[-1, 0].set_xlabel("IQM of the normalised improvement (95% CI)")
    _save(plt, fig, path)


def _grid(n: int, width: float = 4.0, height: float = 3.2):
    plt = _plt()
    cols = min(3, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height * rows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return plt, fig, list(axes.flat[:n])


def _label_panel(ax, title: str, xlabel: str, ylabel: str):
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def _save(plt, fig, path, suptitle: str | None = None, rect=(0, 0, 1, 1)):
    """`rect`: the part of the figure the panels are laid out in (room left for a figure legend)."""
    if suptitle:
        fig.suptitle(suptitle)
    fig.tight_layout(rect=rect)
    fig.savefig(path, dpi=120)
    plt.close(fig)


@lru_cache(maxsize=None)
def default_samples(method: str, profile: str) -> int:
    """The method's candidates per batch in the profile (what `samples` 0 in a row means)."""
    from .. import config

    return int(config.profile(profile).get("optim", {}).get(method, {}).get("samples", 0))


def on_shared_runs(by_variant: dict) -> tuple[dict, int]:
    """{variant: {(goal, seed): improvement}} -> ({variant: improvements of the runs every variant has, in one
    order}, how many runs that is): an ablation compares variants on the same goals and seeds."""
    shared = sorted(set.intersection(*(set(v) for v in by_variant.values())))
    return {k: [v[run] for run in shared] for k, v in by_variant.items()}, len(shared)


def plot_samples(rows, path) -> bool:
    """D-Cubed's improvement (mean +- std over runs) against candidates per reverse step, per task; one line per
    (profile, budget), over the (goal, seed) runs that every sample count of the line has, so that no point
    averages other goals than its neighbours. Drawn when some task has such runs at two or more sample counts."""
    runs = defaultdict(lambda: defaultdict(dict))  # (task, profile, budget) -> samples -> (goal, seed) -> improvement
    for r in rows:
        if r["method"] == "dcubed":
            samples = r["samples"] or default_samples("dcubed", r["profile"])
            runs[(r["task"], r["profile"], r["budget"])][samples].setdefault((r["goal"], r["seed"]),
                                                                               r["normalised_improvement"])
    curves = {key: on_shared_runs(by_samples) for key, by_samples in runs.items() if len(by_samples) >= 2}
    curves = {key: c for key, c in curves.items() if c[1]}
    if not curves:
        return False
    tasks = [t for t in _tasks(rows) if any(k[0] == t for k in curves)]
    plt, fig, axes = _grid(len(tasks))
    for ax, task in zip(axes, tasks):
        for (t, profile, budget), (by_samples, n) in sorted(curves.items()):
            if t != task:
                continue
            s = sorted(by_samples)
            mean = np.array([np.mean(by_samples[k]) for k in s])
            std = np.array([np.std(by_samples[k]) for k in s])
            ax.errorbar(s, mean, yerr=std, marker="o", capsize=3,
                        label=f"{profile}, budget {budget} ({n} run{'s' * (n > 1)})")
            ax.set_xticks(s)
        _label_panel(ax, task.capitalize(), "samples per reverse step", "normalised improvement")
    _save(plt, fig, path, "D-Cubed: number of samples (mean ± std over the runs every count has)")
    return True


def plot_pair(rows, methods: tuple[str, ...], title: str, path) -> bool:
    """Methods that differ in one ingredient, side by side per task (mean +- std over the goal x seed runs they
    all have), at the setting (profile, budget, samples) they share with the most rows. Drawn when they share a
    setting and a run."""
    settings = [{_setting(r) for r in rows if r["method"] == m} for m in methods]
    shared = set.intersection(*settings)
    if not shared:
        return False
    setting = max(sorted(shared), key=lambda s: sum(_setting(r) == s and r["method"] in methods for r in rows))
    rows = [r for r in rows if r["method"] in methods and _setting(r) == setting]
    per_task = {}
    for t in _tasks(rows):
        runs = {m: {(r["goal"], r["seed"]): r["normalised_improvement"] for r in rows if r["method"] == m
                    and r["task"] == t} for m in methods}
        values, n = on_shared_runs(runs)
        if n:
            per_task[t] = values
    tasks = list(per_task)
    if not tasks:
        return False
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(5.5, 0.8 * len(tasks) * len(methods) + 2.5), 4.0))
    width = 0.8 / len(methods)
    x = np.arange(len(tasks))
    for i, m in enumerate(methods):
        v = [per_task[t][m] for t in tasks]
        ax.bar(x + (i - (len(methods) - 1) / 2) * width, [np.mean(a) for a in v], width,
               yerr=[np.std(a) for a in v], capsize=3, label=f"{m} (n={sum(map(len, v))})")
    ax.set_xticks(x, [t.capitalize() for t in tasks])
    ax.set_ylabel("normalised improvement")
    ax.set_title(f"{title}\n({_describe(setting)}; mean ± std over the runs both have)", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    _save(plt, fig, path)
    return True


@lru_cache(maxsize=None)
def initial_in_loop_cost(task: str, goal: int, profile: str) -> float:
    """In-loop cost of the task's initial state to goal `goal`, scored as the optimisers score candidates
    (Problem.d0_in_loop, without starting a simulator). The rows keep only best-so-far costs; the improvement
    curve needs the cost before the first step."""
    from ..sim.goals import load_goal
    from ..sim.tasks import build_scene, get_task
    from .cost import ShapeCost

    particles = np.asarray(build_scene(get_task(task), profile).particles, dtype=np.float32)
    return float(ShapeCost(load_goal(task, goal, profile), len(particles), profile).in_loop(particles)[0])


def step_curves(rows) -> dict[tuple[str, str], np.ndarray]:
    """{(label, task): mean over runs of max(0, 1 - best-so-far in-loop cost / initial in-loop cost) at each
    optimisation step (the i-th curve entry)} for the diffusion methods. Where runs have different numbers of
    steps, step i averages the runs that reached it."""
    out = {}
    for label, group in labelled(rows).items():
        if group[0]["method"] not in DIFFUSION_METHODS:
            continue
        for task in _tasks(group):
            curves = []
            for r in group:
                if r["task"] == task and r["curve"]:
                    initial = initial_in_loop_cost(task, r["goal"], r["profile"])
                    curves.append([max(0.0, 1.0 - cost / initial) for _, cost in r["curve"]])
            if curves:
                steps = max(map(len, curves))
                out[(label, task)] = np.array([np.mean([c[i] for c in curves if len(c) > i]) for i in range(steps)])
    return out


def plot_steps(rows, path) -> bool:
    """Improvement of the best-so-far in-loop cost against the optimisation step, one panel per task, one line
    per diffusion method. Drawn when there are rows of a diffusion method."""
    curves = step_curves(rows)
    if not curves:
        return False
    from matplotlib.ticker import MaxNLocator

    tasks = [t for t in _tasks(rows) if any(k[1] == t for k in curves)]
    labels = list(dict.fromkeys(label for label, _ in curves))  # labelled()'s order
    plt, fig, axes = _grid(len(tasks))
    cmap = plt.get_cmap("tab10" if len(labels) <= 10 else "tab20")
    # one colour and dash per method in every panel (the dashes tell apart lines that coincide)
    style = {label: dict(color=cmap(i % cmap.N), linestyle=("-", "--", ":", "-.")[i % 4], marker=".")
             for i, label in enumerate(labels)}
    for ax, task in zip(axes, tasks):
        for (label, t), c in curves.items():
            if t == task:
                ax.plot(np.arange(1, len(c) + 1), c, label=label, **style[label])
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_title(task.capitalize())
        ax.set_xlabel("optimisation step")
        ax.set_ylabel("improvement of the in-loop cost")
        ax.grid(alpha=0.3)
    handles = [plt.Line2D([], [], label=label, **style[label]) for label in labels]
    fig.legend(handles=handles, loc="lower center", ncol=min(4, len(labels)), fontsize=8, frameon=False)
    _save(plt, fig, path, "Improvement over the diffusion steps: max(0, 1 - best cost so far / initial cost), "
                          "mean over runs", rect=(0, 0.04 * (-(-len(labels) // 4)) + 0.02, 1, 1))  # legend below
    return True


def dcubed_settings(rows) -> list[tuple[str, int, list[dict]]]:
    """(profile, budget, the rows at that setting) for every setting where D-Cubed ran at its default samples;
    rows of sample-count ablations are left out, so they are never compared as D-Cubed's own."""
    main = [r for r in rows if r["samples"] in (0, None)]
    settings = sorted({(r["profile"], r["budget"]) for r in main if r["method"] == "dcubed"})
    return [(profile, budget, [r for r in main if (r["profile"], r["budget"]) == (profile, budget)])
            for profile, budget in settings]


def claim_markdown(rows) -> str:
    """The paper's claim, checked on the rows: per task, D-Cubed's mean normalised improvement against each
    baseline's, at every (profile, budget) where D-Cubed ran at its default samples. Baselines without rows
    for a task are named, so a "yes" over a partial table is not read as more than it is."""
    lines = ["## The paper's claim: D-Cubed's mean improvement beats every baseline's on every task", "",
             "No motion: hold_still's mean, the dough settling by itself (the floor), where it was run.", ""]
    settings = dcubed_settings(rows)
    if not settings:
        return "\n".join(lines + ["No dcubed rows at the default samples yet.", ""])
    for profile, budget, here in settings:
        lines += [f"{profile} profile, budget {budget} (mean over goals x seeds, n runs):", "",
                  "| task | D-Cubed | best baseline | D-Cubed beats every baseline run | baselines not run | no motion |",
                  "|---|---|---|---|---|---|"]
        wins = tasks = 0
        for task in _tasks(here):
            means = {m: [r["normalised_improvement"] for r in here if r["method"] == m and r["task"] == task]
                     for m in ("dcubed",) + BASELINES}
            d = means.pop("dcubed")
            ran = {m: v for m, v in means.items() if v}
            if not d or not ran:
                continue
            best = max(ran, key=lambda m: np.mean(ran[m]))
            beats = all(np.mean(d) > np.mean(v) for v in ran.values())
            tasks += 1
            wins += beats
            missing = ", ".join(m for m in BASELINES if m not in ran) or "–"
            still = [r["normalised_improvement"] for r in here if r["method"] == "hold_still" and r["task"] == task]
            lines.append(f"| {task.capitalize()} | {np.mean(d):.3f} (n={len(d)}) | {best} {np.mean(ran[best]):.3f} "
                         f"(n={len(ran[best])}) | {'yes' if beats else 'no'} | {missing} | "
                         f"{f'{np.mean(still):.3f}' if still else '–'} |")
        if not tasks:
            lines += ["", "No task has both D-Cubed and baseline rows at this setting yet.", ""]
            continue
        lines += ["", f"D-Cubed beats every baseline run on {wins} of {tasks} tasks: the claim "
                      f"{'holds' if wins == tasks else 'does not hold'} at this setting"
                      f"{' (over the baselines run so far)' if wins == tasks else ''}.", ""]
    return "\n".join(lines)


def paired_difference(a, b, reps: int = 5000, seed: int = 0) -> tuple[float, float, float]:
    """Mean of a - b over paired runs (the same goal and seed) and its 95% percentile bootstrap CI, the pairs
    resampled with replacement."""
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    idx = np.random.default_rng(seed).integers(0, len(d), size=(reps, len(d)))
    means = d[idx].mean(axis=1)
    return float(d.mean()), float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def paired_markdown(rows, reps: int = 5000) -> str:
    """Per task, D-Cubed against each gradient-free baseline on the runs both have (same goal and seed): the
    mean difference with its bootstrap CI, and a verdict that says plainly where D-Cubed is not ahead: "ahead"
    only where the whole CI is above 0, "behind" where it is below, else "not separable". The mean difference
    is also given seed by seed: the runs of one seed share each method's first random draws across goals (no
    method's first candidates depend on the goal), so the runs are only as many independent draws as seeds."""
    lines = ["## D-Cubed against each gradient-free baseline, task by task (paired runs)", ""]
    for profile, budget, here in dcubed_settings(rows):
        score = {(r["method"], r["task"], r["goal"], r["seed"]): float(r["normalised_improvement"]) for r in here}
        table, ahead, tasks = [], [], 0
        for task in _tasks(here):
            verdicts = {}
            for m in GRADIENT_FREE:
                runs = sorted((g, s) for (mm, t, g, s) in score if mm == m and t == task
                              and ("dcubed", task, g, s) in score)
                if not runs:
                    continue
                d = [score[("dcubed", task, g, s)] for g, s in runs]
                b = [score[(m, task, g, s)] for g, s in runs]
                mean, lo, hi = paired_difference(d, b, reps)
                diff = [x - y for x, y in zip(d, b)]
                by_seed = " / ".join(f"s{seed} {np.mean([v for (_, s), v in zip(runs, diff) if s == seed]):+.3f}"
                                     for seed in sorted({s for _, s in runs}))
                verdicts[m] = "ahead" if lo > 0 else "behind" if hi < 0 else "not separable"
                if len(runs) < MIN_CLAIM_RUNS:
                    verdicts[m] += f" (n < {MIN_CLAIM_RUNS}: no claim)"
                table.append(f"| {task.capitalize()} | {m} | {len(runs)} | {np.mean(d):.3f} | {np.mean(b):.3f} | "
                             f"{mean:+.3f} [{lo:+.3f}, {hi:+.3f}] | {by_seed} | {verdicts[m]} |")
            if verdicts:
                tasks += 1
                if len(verdicts) == len(GRADIENT_FREE) and all(v == "ahead" for v in verdicts.values()):
                    ahead.append(task)
        if not table:
            continue
        lines += [f"{profile} profile, budget {budget}:", "",
                  "| task | baseline | paired runs | D-Cubed | baseline | D-Cubed - baseline [95% CI] | by seed | "
                  "verdict |",
                  "|---|---|---|---|---|---|---|---|", *table, "",
                  f"D-Cubed is ahead of all three gradient-free baselines (every CI above 0, on at least "
                  f"{MIN_CLAIM_RUNS} paired runs) on {len(ahead)} of {tasks} tasks"
                  + (f" ({', '.join(ahead)})" if ahead else "")
                  + f". The CI is a percentile bootstrap of the mean paired difference ({reps} resamples of the "
                  "runs); with a handful of pairs it is wide, so \"not separable\" is the honest reading of a small "
                  "mean difference. It also treats the runs as independent, and they are not: the runs of one seed "
                  "share each method's first random draws across goals, so the CI is narrower than the evidence, "
                  "most plainly where the seeds' differences (\"by seed\", s<seed> <mean difference>) disagree.", ""]
    if len(lines) == 2:
        lines += ["No task has D-Cubed and gradient-free baseline rows on the same goals and seeds yet.", ""]
    return "\n".join(lines)


def write_report(rows, out="docs/eval", reps: int = 5000, log=print) -> list[Path]:
    """Draw every figure the rows support into `out` and write report.md (IQM section + figure list);
    returns the paths written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = [r for r in rows if r.get("normalised_improvement") is not None]
    written, md = [], ["# Evaluation report", "",
                       f"Drawn by `dcubed eval` (or `dcubed eval --report-only`) from {len(rows)} result rows.", ""]
    if not rows:
        md.append("No results yet.")
    else:
        estimates = iqm_estimates(rows, reps=reps)
        plot_iqm(estimates, out / "iqm.png")
        written.append(out / "iqm.png")
        md += [claim_markdown(rows), paired_markdown(rows, reps), iqm_markdown(estimates, reps),
               "![IQM](iqm.png)", "",
               "## Ablations and curves", ""]
        figures = [
            ("ablation_samples.png", "number of samples", "dcubed rows at two or more sample counts in one task",
             lambda p: plot_samples(rows, p)),
            ("ablation_skills.png", "with/without skills", "dcubed and dcubed_raw rows at a shared setting",
             lambda p: plot_pair(rows, ("dcubed", "dcubed_raw"), "Skills: latent skills vs raw actions", p)),
            ("ablation_grad.png", "with/without gradient guidance", "dcubed and dcubed_grad rows at a shared setting",
             lambda p: plot_pair(rows, ("dcubed", "dcubed_grad"), "Extra gradient guidance", p)),
            ("improvement_steps.png", "improvement over the diffusion steps", "rows of a diffusion method",
             lambda p: plot_steps(rows, p)),
        ]
        for name, what, needs, draw in figures:
            if draw(out / name):
                written.append(out / name)
                md += [f"- {what}: [{name}]({name})", "", f"  ![{what}]({name})", ""]
            else:
                (out / name).unlink(missing_ok=True)  # a figure of rows that are gone would mislead
                md += [f"- {what}: not drawn (needs {needs})", ""]
    (out / "report.md").write_text("\n".join(md).rstrip() + "\n")
    written.append(out / "report.md")
    log(f"report: {', '.join(str(p) for p in written)}")
    return written
