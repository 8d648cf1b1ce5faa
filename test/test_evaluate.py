"""The evaluation runner resumes without repeating finished runs, survives a line cut short, and tables
its results in the paper's layout."""
import json
import os
import subprocess
from dataclasses import asdict
from pathlib import Path

from dcubed_ros.optim.evaluate import evaluate, group_state_path, load_results, table


def test_runner_resumes_tables_and_draws_the_results_sheet_from_each_saved_plan(tmp_path):
    """One real evaluation (three methods, each run in a process of its own): it resumes without repeating a
    finished run and survives a line cut short; every run saves the plan it returned (plans/*.npy); the sheet
    shows D-Cubed beside the best baseline on a goal and seed both ran (never the no-motion floor), and a saved
    plan rolled out again scores what its row recorded. (One evaluation for all of it: each run costs a
    process start and a simulator compile.)"""
    import cv2

    from dcubed_ros.optim.results_sheet import final_shapes, pick_runs, write_sheet

    kw = dict(methods=["dcubed", "mppi", "hold_still"], tasks=["flip"], goals=[4], seeds=[0], budget=2, samples=2,
              out=tmp_path, arch="cpu", log=lambda *a: None)
    rows = evaluate(**kw, report=False)
    assert len(rows) == 3 and {r["method"] for r in rows} == {"dcubed", "mppi", "hold_still"}
    assert all(0 <= r["normalised_improvement"] <= 1 for r in rows)
    assert {r["method"]: r["evaluations"] for r in rows} == {"dcubed": 2, "mppi": 2, "hold_still": 1}
    head = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True,
                          cwd=Path(__file__).parent).stdout.strip()
    assert head and all(r["commit"].split("+")[0] == head for r in rows)  # which code made each row
    lines = (tmp_path / "results.jsonl").read_text().splitlines()
    # a crash left half a line behind: it is skipped and that run (only) is done again
    (tmp_path / "results.jsonl").write_text("\n".join(lines[:2]) + "\n" + lines[2][:20])
    rows = evaluate(**kw, report=False)
    assert len(rows) == 3 and len(load_results(tmp_path / "results.jsonl")) == 3
    again = evaluate(**kw, report=False)  # nothing left to do
    assert len(again) == 3 and len((tmp_path / "results.jsonl").read_text().splitlines()) == 4
    md = (tmp_path / "table.md").read_text()
    assert "| method | Flip |" in md and "| dcubed |" in md and "(n=1)" in md
    assert "| dcubed | " in table([json.loads(lines[0])]).splitlines()[4]

    plans = {r["method"]: np.load(tmp_path / r["plan_file"]) for r in rows}
    assert all(p.shape == (150, 16) for p in plans.values()) and not plans["hold_still"].any()
    pick = pick_runs(rows)["flip"]
    assert pick["dcubed"]["method"] == "dcubed" and pick["baseline"]["method"] == "mppi" and pick["n"] == 1
    _, rolled = final_shapes("flip", 4, "quick", [plans["dcubed"], plans["mppi"]])
    for method, imp in zip(("dcubed", "mppi"), rolled):
        recorded = next(r["normalised_improvement"] for r in rows if r["method"] == method)
        assert imp == pytest.approx(recorded, abs=2e-3)
    path = write_sheet(rows, tmp_path, log=lambda *a: None)
    assert cv2.imread(str(path)).shape == (200, 4 * 240, 3)  # one task: start, goal, D-Cubed, baseline
    assert "| flip | 4, 0 |" in (tmp_path / "sheet.md").read_text()
    assert write_sheet([r for r in rows if r["method"] != "mppi"], tmp_path / "none") is None


def test_rows_measured_on_other_goal_files_or_settings_are_run_again_and_left_out_of_the_table():
    """Regenerated goals (another simulator) or changed method settings make the old rows another measurement:
    evaluate() runs those cells again (their keys differ) and the table and the report use only rows on the
    goal files and settings of now. A row from before settings were recorded counts as of today's, unless its
    method's code has had a revision since (planning.CODE_REVISIONS: D-Cubed's has)."""
    from dcubed_ros.optim.evaluate import current_digests, current_rows, key_of
    from dcubed_ros.optim.planning import settings_digest
    from dcubed_ros.sim.goals import version

    now = version("flip")
    before_versions = _row("dcubed", "flip", 0, 0.9)
    del before_versions["goals"]  # a row from before rows recorded their goal file
    other_goals = {**_row("dcubed", "flip", 1, 0.8), "goals": "0123456789ab"}
    other_settings = {**_row("dcubed", "flip", 2, 0.7), "settings": "0123456789"}
    current = _row("dcubed", "flip", 0, 0.2)
    digest = settings_digest("dcubed", "quick", "flip", budget=30)  # a row's budget (_row: 30)
    recorded = {**_row("mppi", "flip", 0, 0.3), "settings": settings_digest("mppi", "quick", "flip")}
    before_digests = [_row(m, "flip", 1, 0.4) for m in ("mppi", "dcubed")]
    for r in before_digests:
        del r["settings"]
    kept, left_out = current_rows([before_versions, other_goals, other_settings, current, recorded, *before_digests])
    assert kept == [current, recorded, before_digests[0]] and left_out == 4
    digests = current_digests()
    assert key_of(current).goals == now and key_of(before_versions) != key_of(current)
    assert key_of(current, digests).settings == digest != key_of(other_settings, digests).settings
    assert settings_digest("dcubed", "quick") != settings_digest("dcubed_strided", "quick")  # the settings differ
    md = table(kept)
    assert "0.200" in md and "0.900" not in md and "0.800" not in md and "0.700" not in md


def test_a_two_hand_setting_leaves_the_one_hand_tasks_rows_as_they_are(monkeypatch):
    """Settings only two-hand tasks read (planning.TWO_HAND_SETTINGS, e.g. D-Cubed's coupled_hands) enter the
    digest of a two-hand task's rows and not a one-hand task's, so turning one on re-runs Bun and not Flip."""
    from dcubed_ros.optim import planning

    real = planning.optimiser_settings
    off = lambda m, p: {k: v for k, v in real(m, p).items() if k != "coupled_hands"}
    monkeypatch.setattr(planning, "optimiser_settings", off)
    before = {t: planning.settings_digest("dcubed", "quick", t) for t in ("flip", "bun")}
    assert before["flip"] == before["bun"] == planning.settings_digest("dcubed", "quick")
    monkeypatch.setattr(planning, "optimiser_settings", lambda m, p: {**off(m, p), "coupled_hands": 0.5})
    assert planning.settings_digest("dcubed", "quick", "flip") == before["flip"]
    assert planning.settings_digest("dcubed", "quick", "bun") != before["bun"]


def test_a_row_from_before_settings_were_recorded_is_stale_once_its_method_couples_hands(monkeypatch):
    """Rows without a digest were run before the two-hand settings existed (coupled_hands off): they stay
    current where the method still leaves them off, and on a one-hand task; not on a two-hand task once the
    method turns one on (Diffusion-ES's first Bun rows are not of its coupled setting)."""
    from dcubed_ros.optim.evaluate import current_digests, key_of
    from dcubed_ros.optim import planning

    real = planning.optimiser_settings
    off = lambda m, p: {k: v for k, v in real(m, p).items() if k != "coupled_hands"}
    old = [_row("diffusion_es", task, 0, 0.3) for task in ("bun", "flip")]
    for r in old:
        del r["settings"]  # from before digests
    for settings, stale in ((off, set()), (lambda m, p: {**off(m, p), "coupled_hands": 0.5}, {"bun"})):
        monkeypatch.setattr(planning, "optimiser_settings", settings)
        digests = current_digests()
        found = {r["task"] for r in old if key_of(r, digests).settings != digests("diffusion_es", "quick", r["task"])}
        assert found == stale


def test_a_run_budget_re_marks_the_rows_of_the_budgets_it_splits_and_no_others(monkeypatch):
    """D-Cubed's run_budget enters a row's digest as the restarts it makes at the row's budget: turning on 30
    re-runs the budget-90 cells (3 runs) and keeps the budget-30 rows (one run, as before)."""
    from dcubed_ros.optim import planning

    real = planning.optimiser_settings
    without = {k: v for k, v in real("dcubed", "quick").items() if k != "run_budget"}
    monkeypatch.setattr(planning, "optimiser_settings", lambda m, p: dict(without))
    plain = {b: planning.settings_digest("dcubed", "quick", "flip", budget=b) for b in (30, 60, 90)}
    monkeypatch.setattr(planning, "optimiser_settings", lambda m, p: {**without, "run_budget": 30})
    split = {b: planning.settings_digest("dcubed", "quick", "flip", budget=b) for b in (30, 60, 90)}
    assert split[30] == plain[30] and split[60] != plain[60] and split[90] != plain[90] and split[60] != split[90]


def test_a_code_revision_re_marks_its_methods_rows_and_no_others(monkeypatch):
    """A code change that alters what a method draws from the same settings and seed bumps its entry in
    planning.CODE_REVISIONS: that method's rows of the earlier code are then another measurement and run again;
    the other methods' digests do not move."""
    from dcubed_ros.optim import planning
    from dcubed_ros.optim.evaluate import current_rows

    old_code = {**_row("dcubed", "flip", 0, 0.5), "settings": planning.settings_digest("dcubed", "quick", "flip",
                                                                                         budget=30, revision=1)}
    new_code, other = _row("dcubed", "flip", 0, 0.6), _row("mppi", "flip", 0, 0.3)
    assert current_rows([old_code, new_code, other]) == ([new_code, other], 1)
    assert other["settings"] == planning.settings_digest("mppi", "quick", "flip", budget=30, revision=1)
    monkeypatch.setitem(planning.CODE_REVISIONS, "mppi", 2)
    assert current_rows([new_code, other]) == ([new_code], 1)


def test_wrap_is_also_tabled_relative_to_holding_still():
    """On Wrap the dough's settling alone scores most of the normalised improvement: the table also gives each
    method's gain over holding still on the same goal, max(0, (d_hold - dT) / d_hold)."""
    rows = [{**_row("hold_still", "wrap", 0, 0.5), "final_distance": 0.05},
            {**_row("dcubed", "wrap", 0, 0.6), "final_distance": 0.04},
            {**_row("dcubed", "wrap", 1, 0.7), "final_distance": 0.03},
            {**_row("mppi", "wrap", 0, 0.4), "final_distance": 0.06}]
    md = table(rows)
    assert "Wrap relative to holding still" in md
    assert "| quick, 30 | dcubed | 0.300 ± 0.100 (n=2) |" in md and "| quick, 30 | mppi | 0.000 ± 0.000 (n=1) |" in md
    assert "relative to holding still" not in table(rows[1:])  # no floor measured: nothing to compare with


def test_table_keeps_budgets_and_sample_counts_apart():
    rows = [_row("dcubed", "flip", 0, 0.2), _row("dcubed", "flip", 1, 0.4), _row("dcubed", "flip", 0, 0.9, samples=4),
            _row("mppi", "flip", 0, 0.1), _row("dcubed", "flip", 0, 0.7, budget=90)]
    md = table(rows)
    b30, b90 = md.split("The paper's figures")[0].split("quick profile, budget 90 rollouts:")
    assert "quick profile, budget 30 rollouts:" in b30
    assert "| dcubed (samples default) | 0.300 ± 0.100 (n=2) |" in b30 and "| dcubed (samples 4) | 0.900" in b30
    assert "| mppi | 0.100" in b30 and "| dcubed | 0.700 ± 0.000 (n=1) |" in b90 and "mppi" not in b90


def test_table_gives_the_papers_figures_beside_ours_on_the_tasks_it_shows():
    """The paper's Table 1 (shipped as data) is printed under our blocks, on the tasks our rows cover."""
    md = table([_row("dcubed", "flip", 0, 0.2), _row("mppi", "rope", 0, 0.1)])
    ours, paper = md.split("The paper's figures")
    assert "| dcubed | " in ours and "(paper)" not in ours
    assert "| method | Rope | Flip |" in paper
    assert "| dcubed (paper) | 0.741 ± 0.031 | 0.909 ± 0.025 |" in paper
    assert "| diffusion_es (paper) | 0.192 ± 0.059 | 0.678 ± 0.032 |" in paper


# --- the report ------------------------------------------------------------------------------------------

import os
from dataclasses import asdict

import numpy as np
import pytest

from dcubed_ros.optim import report
from dcubed_ros.optim.evaluate import RunKey

PNG = b"\x89PNG\r\n\x1a\n"


def _row(method, task, seed, improvement, samples=0, goal=0, budget=30, curve=((9, 0.09), (18, 0.08))):
    """A result row measured on the shipped goals with today's settings and code, as evaluate() records one
    (rows of other goal files or settings are left out of tables); a made-up method records no settings."""
    from dcubed_ros.optim.planning import METHODS, settings_digest
    from dcubed_ros.sim.goals import version

    row = {"method": method, "task": task, "goal": goal, "seed": seed, "budget": budget, "samples": samples,
           "profile": "quick", "goals": version(task), "normalised_improvement": improvement, "d0": 0.1,
           "final_distance": 0.1, "in_loop_cost": curve[-1][1], "evaluations": curve[-1][0],
           "curve": [list(c) for c in curve], "wall_s": 1.0}
    if method in METHODS:
        row["settings"] = settings_digest(method, "quick", task, budget=budget)
    return row


def _ablation_rows():
    rows = []
    for task in ("folding", "flip"):
        for seed in range(3):
            for method, base in (("dcubed", 0.4), ("dcubed_raw", 0.2), ("dcubed_grad", 0.5), ("mppi", 0.1)):
                rows.append(_row(method, task, seed, base + 0.01 * seed))
            for samples in (4, 16):  # the samples ablation; 0 (above) is the profile's 8
                rows.append(_row("dcubed", task, seed, 0.3 + samples / 100, samples=samples))
    return rows


def test_report_draws_what_the_rows_support(tmp_path):
    rows = _ablation_rows()
    written = report.write_report(rows, tmp_path, reps=200, log=lambda *a: None)
    names = {"iqm.png", "ablation_samples.png", "ablation_skills.png", "ablation_grad.png", "improvement_steps.png"}
    assert {p.name for p in written} == names | {"report.md"}
    for n in names:
        assert (tmp_path / n).read_bytes()[:8] == PNG and (tmp_path / n).stat().st_size > 5000
    md = (tmp_path / "report.md").read_text()
    # dcubed ran at three sample counts: one IQM label per setting; mppi 0.10, 0.11, 0.12 on both tasks
    assert "| dcubed (samples default) |" in md and "| dcubed (samples 16) |" in md
    mppi = next(line for line in md.splitlines() if line.startswith("| mppi |"))
    assert "| 0.110 |" in mppi and "3 x 2" in mppi and "folding, flip" in mppi
    assert "not drawn" not in md and "cover different tasks" not in md

    # only baseline rows: no ablation or diffusion-step figure, and the stale ones are removed
    report.write_report([r for r in rows if r["method"] == "mppi"], tmp_path, reps=200, log=lambda *a: None)
    assert not any((tmp_path / n).exists() for n in names - {"iqm.png"})
    assert (tmp_path / "report.md").read_text().count("not drawn") == 4

    # the CLI: --report-only redraws table and report from results.jsonl and runs nothing
    from dcubed_ros.cli import main

    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert main(["eval", "--report-only", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "ablation_grad.png").is_file() and "| dcubed_grad |" in (tmp_path / "table.md").read_text()
    assert main(["eval", "--report-only", "--out", str(tmp_path / "empty")]) == 1

    # task names as the paper writes them are accepted; an unknown one is refused before anything runs
    from dcubed_ros.cli import task_names

    assert task_names("Rope, Folding", []) == ["rope", "folding"]
    assert main(["eval", "--methods", "mppi", "--tasks", "Rope,Bunn", "--out", str(tmp_path / "bad")]) == 2
    assert not (tmp_path / "bad").exists()


def test_ablations_compare_only_the_runs_every_variant_has(tmp_path):
    """B = 16 run on goal 0 only, B = 8 on goals 0 and 1: a mean over both goals beside one over goal 0 would
    compare goals, not sample counts."""
    rows = [_row("dcubed", "flip", 0, 0.2, goal=0), _row("dcubed", "flip", 0, 0.9, goal=1),
            _row("dcubed", "flip", 0, 0.4, goal=0, samples=16)]
    assert report.plot_samples(rows, tmp_path / "s.png")  # drawn over goal 0
    assert not report.plot_samples(rows[1:], tmp_path / "t.png")  # the two counts share no run: nothing to draw
    grad = [_row("dcubed_grad", "flip", 0, 0.2, goal=1)]  # the same holds for a with/without pair
    assert report.plot_pair(rows[:2] + grad, ("dcubed", "dcubed_grad"), "g", tmp_path / "g.png")
    assert not report.plot_pair(rows[:1] + grad, ("dcubed", "dcubed_grad"), "g", tmp_path / "h.png")


def test_report_checks_the_papers_claim_per_task():
    rows = [_row("dcubed", "folding", s, 0.5) for s in range(2)] + [_row("mppi", "folding", s, 0.4) for s in range(2)]
    rows += [_row("dcubed", "flip", 0, 0.2), _row("diffusion_es", "flip", 0, 0.3), _row("mppi", "flip", 0, 0.1)]
    rows += [_row("dcubed", "flip", 0, 0.9, samples=16)]  # an ablation setting: not D-Cubed's row
    rows += [_row("hold_still", "folding", 0, 0.6)]  # the no-motion floor: shown, but no baseline
    md = report.claim_markdown(rows)
    folding = next(line for line in md.splitlines() if line.startswith("| Folding |"))
    flip = next(line for line in md.splitlines() if line.startswith("| Flip |"))
    assert "0.500 (n=2)" in folding and "mppi 0.400" in folding and "| yes |" in folding
    assert "skill_mppi, diffusion_es, ldm_guidance, grad_opt | 0.600 |" in folding  # what was not run is said
    assert flip.endswith("| – |")  # no hold_still row for Flip
    assert "0.200 (n=1)" in flip and "diffusion_es 0.300" in flip and "| no |" in flip
    assert "on 1 of 2 tasks: the claim does not hold" in md
    assert "holds" in report.claim_markdown([r for r in rows if r["task"] == "folding"])
    alone = report.claim_markdown([r for r in rows if r["method"] == "dcubed"])  # nothing to compare with
    assert "No task has both D-Cubed and baseline rows" in alone and "holds" not in alone


def test_d_cubed_is_called_ahead_of_a_baseline_only_where_the_paired_ci_is_above_zero():
    """Per task and gradient-free baseline, on the (goal, seed) runs both have: ahead only where every
    resampled mean difference is above 0; a difference inside the runs' spread is "not separable". The mean
    difference is also given seed by seed (a seed's runs share their first draws across goals)."""
    rows = []
    for g in range(3):
        for s in range(2):
            rows += [_row("dcubed", "folding", s, 0.6 + 0.01 * g + 0.02 * s, goal=g),
                     _row("mppi", "folding", s, 0.3, goal=g),
                     _row("skill_mppi", "folding", s, 0.4, goal=g), _row("diffusion_es", "folding", s, 0.5, goal=g)]
            noisy = 0.5 + (0.3 if (g + s) % 2 else -0.3)  # D-Cubed's flip runs straddle the baseline's
            rows += [_row("dcubed", "flip", s, noisy, goal=g), _row("mppi", "flip", s, 0.5, goal=g),
                     _row("skill_mppi", "flip", s, 0.7, goal=g), _row("diffusion_es", "flip", s, 0.1, goal=g)]
    rows += [_row("mppi", "flip", 5, 0.0, goal=4)]  # no D-Cubed run on that goal and seed: not paired
    rows += [_row("grad_opt", "flip", 0, 1.0)]  # a gradient baseline: not in this comparison
    md = report.paired_markdown(rows, reps=500)
    line = {(ln.split(" | ")[0][2:], ln.split(" | ")[1]): ln for ln in md.splitlines() if ln.startswith("| F")}
    assert set(line) == {(t, m) for t in ("Folding", "Flip") for m in ("mppi", "skill_mppi", "diffusion_es")}
    assert all(line[("Folding", m)].endswith("| ahead |") for m in ("mppi", "skill_mppi", "diffusion_es"))
    assert "| 6 | 0.620 | 0.300 | +0.320 [" in line[("Folding", "mppi")]  # the runs' spread: 0.300 .. 0.340
    lo, hi = (float(v) for v in line[("Folding", "mppi")].split("[")[1].split("]")[0].split(","))
    assert 0.300 <= lo < 0.320 < hi <= 0.340
    assert line[("Flip", "mppi")].endswith("| not separable |") and "| 6 |" in line[("Flip", "mppi")]
    assert "| s0 +0.310 / s1 +0.330 |" in line[("Folding", "mppi")]
    assert "| s0 -0.100 / s1 +0.100 |" in line[("Flip", "mppi")]  # seed 0 two runs low of three, seed 1 two high
    assert line[("Flip", "skill_mppi")].endswith("| not separable |")
    assert line[("Flip", "diffusion_es")].endswith("| ahead |")
    assert "ahead of all three gradient-free baselines (every CI above 0, on at least 6 paired runs) on 1 of 2 " \
           "tasks (folding)" in md
    few = report.paired_markdown([r for r in rows if r["task"] == "folding" and r["goal"] < 2], reps=500)
    assert "| Folding | mppi | 4 |" in few and "| ahead (n < 6: no claim) |" in few and "on 0 of 1 tasks." in few
    assert "No task has" in report.paired_markdown([r for r in rows if r["method"] != "dcubed"])


def test_iqm_is_rliables_and_by_hand():
    from rliable import metrics

    # method a: 4 runs x 2 tasks, scores 0.0 .. 0.7; the IQM drops the 2 lowest and 2 highest: mean(0.2..0.5)
    rows = [_row("a", task, seed, (2 * seed + j) / 10)
            for seed in range(4) for j, task in enumerate(("folding", "flip"))]
    rows += [_row("b", task, seed, 0.25) for seed in range(3) for task in ("folding", "flip")]
    rows.append(_row("b", "flip", 3, 0.9))  # one run more on flip: left out, so that the matrix is runs x tasks
    matrix, tasks, left_out = report.score_matrix([r for r in rows if r["method"] == "a"])
    assert tasks == ["folding", "flip"] and matrix.shape == (4, 2) and left_out == 0
    assert list(matrix[:, 0]) == [0.0, 0.2, 0.4, 0.6] and list(matrix[:, 1]) == [0.1, 0.3, 0.5, 0.7]

    state = np.random.get_state()
    est = {e["label"]: e for e in report.iqm_estimates(rows, reps=500)}
    assert np.random.get_state()[1].tolist() == state[1].tolist()  # the caller's random state is untouched
    a, b = est["a"], est["b"]
    assert a["iqm"] == pytest.approx(0.35) and a["iqm"] == pytest.approx(metrics.aggregate_iqm(matrix))
    assert 0.0 <= a["lo"] < 0.35 < a["hi"] <= 0.7
    assert (b["iqm"], b["lo"], b["hi"], b["runs"], b["left_out"]) == (0.25, 0.25, 0.25, 3, 1)
    again = {e["label"]: e for e in report.iqm_estimates(rows, reps=500)}
    assert (again["a"]["lo"], again["a"]["hi"]) == (a["lo"], a["hi"])  # a redrawn report does not change
    md = report.iqm_markdown(list(est.values()), 500)
    assert "| a | 0.350 | [" in md and "| b | 0.250 | [0.250, 0.250] | 3 x 2 |" in md and "(1 runs left out" in md


def test_step_curves_from_the_initial_in_loop_cost():
    initial = report.initial_in_loop_cost("flip", 0, "quick")
    assert 0 < initial < 1
    rows = [_row("dcubed", "flip", 0, 0.3, curve=((9, 2 * initial), (18, 0.5 * initial), (27, 0.25 * initial))),
            _row("dcubed", "flip", 1, 0.3, curve=((9, initial), (18, 0.5 * initial))),
            _row("mppi", "flip", 0, 0.3)]  # not a diffusion method: no curve
    curves = report.step_curves(rows)
    assert list(curves) == [("dcubed", "flip")]
    # step 1: max(0, 1 - 2) = 0 and 0; step 2: 0.5 and 0.5; step 3: only seed 0 got there, 0.75
    np.testing.assert_allclose(curves[("dcubed", "flip")], [0.0, 0.5, 0.75])


def test_initial_in_loop_cost_is_the_problems():
    from dcubed_ros.optim.problem import Problem

    problem = Problem("flip", 1, "quick", n_envs=1, arch="cpu")
    try:
        assert report.initial_in_loop_cost("flip", 1, "quick") == pytest.approx(problem.d0_in_loop, rel=1e-6)
    finally:
        problem.close()


# --- Ray fan-out -----------------------------------------------------------------------------------------

def test_ray_fan_out_records_and_resumes(tmp_path):
    ray = pytest.importorskip("ray")

    def quick_run(key, arch):
        """A real but cheap run: the untouched initial state's in-loop cost, computed in a Ray worker."""
        import os as worker_os

        from dcubed_ros.optim.report import initial_in_loop_cost

        cost = initial_in_loop_cost(key.task, key.goal, key.profile)
        return {**asdict(key), "normalised_improvement": 0.0, "d0": cost, "final_distance": cost,
                "in_loop_cost": cost, "evaluations": 0, "curve": [[0, cost]], "wall_s": 0.0,
                "pid": worker_os.getpid(), "arch": arch}

    def must_not_run(key, arch):
        raise AssertionError(f"{key} was already done")

    kw = dict(methods=["dcubed", "mppi"], tasks=["flip"], goals=[0, 1], seeds=[0], budget=3, out=tmp_path,
              arch="cpu", log=lambda *a: None, ray="local", workers=2, report=False)
    rows = evaluate(run=quick_run, **kw)
    assert not ray.is_initialized()  # the instance evaluate() started is shut down again
    from dcubed_ros.sim.goals import version

    from dcubed_ros.optim.planning import settings_digest

    keys = {RunKey(m, "flip", g, 0, 3, 0, "quick", version("flip"), settings_digest(m, "quick", "flip", budget=3))
            for m in ("dcubed", "mppi") for g in (0, 1)}
    assert {RunKey(*(r[f] for f in RunKey.__dataclass_fields__)) for r in rows} == keys
    assert all(r["pid"] != os.getpid() and r["arch"] == "cpu" for r in rows)  # ran in Ray workers
    for r in rows:
        assert r["d0"] == pytest.approx(report.initial_in_loop_cost("flip", r["goal"], "quick"))
    lines = (tmp_path / "results.jsonl").read_text().splitlines()
    assert len(lines) == 4 and sorted(lines) == sorted(json.dumps(r) for r in rows)

    again = evaluate(run=must_not_run, **kw)
    assert len(again) == 4 and (tmp_path / "results.jsonl").read_text().splitlines() == lines

    # one result lost: only that run goes to Ray again
    (tmp_path / "results.jsonl").write_text("\n".join(lines[1:]) + "\n")
    rows = evaluate(run=quick_run, **kw)
    after = (tmp_path / "results.jsonl").read_text().splitlines()
    assert len(rows) == 4 and after[:3] == lines[1:] and json.loads(after[3])["goal"] == json.loads(lines[0])["goal"]
    assert json.loads(after[3])["method"] == json.loads(lines[0])["method"]


def test_gradient_cells_of_a_task_are_grouped_to_run_side_by_side():
    from dcubed_ros.optim.evaluate import work_units

    keys = [RunKey(m, t, g, s, 30, 0, "quick") for s in (0, 1) for g in (0, 1) for t in ("folding", "rope")
            for m in ("dcubed", "grad_opt", "ldm_guidance")]
    units = work_units(keys, together=4)
    flat = [k for u in units for k in u]
    assert len(flat) == len(keys) and set(flat) == set(keys)  # every run once
    grouped = [u for u in units if len(u) > 1]
    assert len(grouped) == 4 and all(len(u) == 4 for u in grouped)
    assert all(len({k.task for k in u}) == 1 and len({k.method for k in u}) == 1 for u in grouped)
    assert {u[0].method for u in grouped} == {"grad_opt", "ldm_guidance"}
    assert all(len(u) == 1 for u in units if u[0].method == "dcubed")
    assert len(work_units(keys, together=3)) == 8 + 2 * 4  # 4 cells per method and task: a group of 3 and one alone
    assert all(len(u) == 1 for u in work_units(keys, together=1))


def cut_off_group(keys, arch, state_dir):
    """run_cells' contract with its state file, cheaply: the first attempt saves its state and its process dies
    part way (as at the end of a sitting); the next attempt carries on from what the first saved."""
    path = group_state_path(state_dir, keys)
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(str(os.getpid()))
        os._exit(1)
    return [{**asdict(k), "normalised_improvement": 0.5, "d0": 1.0, "final_distance": 0.5, "in_loop_cost": 0.5,
             "evaluations": k.budget, "curve": [[k.budget, 0.5]], "wall_s": 1.0, "cells_together": len(keys),
             "carried_on_from": int(path.read_text()), "pid": os.getpid()} for k in keys]


def test_a_group_cut_off_is_carried_on_and_its_state_dropped_once_recorded(tmp_path):
    """A group's process dying part way costs only the time since its last saved iteration: the runner starts
    it again, the group gets the state file its first attempt left (in <out>/partial), and the file goes once
    the group's rows are in results.jsonl."""
    rows = evaluate(methods=["grad_opt"], tasks=["rope"], goals=[0, 1], seeds=[0], budget=4, out=tmp_path,
                    log=lambda *a: None, report=False, run_group=cut_off_group)
    assert len(rows) == 2 and {r["goal"] for r in rows} == {0, 1} and all(r["cells_together"] == 2 for r in rows)
    assert all(r["carried_on_from"] != r["pid"] for r in rows)  # the second process carried on the first's state
    assert len(load_results(tmp_path / "results.jsonl")) == 2
    assert list((tmp_path / "partial").iterdir()) == []


def test_a_group_is_run_by_one_process_at_a_time(tmp_path):
    """The same evaluation started twice must not run a group twice over one state file."""
    import pytest

    from dcubed_ros.optim.baselines.resume import held

    path = tmp_path / "partial" / "group.pt"
    with held(path):
        with pytest.raises(RuntimeError, match=f"being run by another process \\(pid {os.getpid()}\\)"):
            with held(path):
                pass
    with held(path):  # free again once the first is done
        pass


WORKER_OF_A_KILLED_EVALUATION = """
import os, time, multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dcubed_ros.optim.evaluate import die_with_parent

def work(_):
    print(os.getpid(), flush=True)
    time.sleep(120)

if __name__ == "__main__":
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(1, mp_context=ctx, max_tasks_per_child=1, initializer=die_with_parent) as pool:
        pool.submit(work, 0).result()
"""


def test_a_killed_evaluation_takes_its_workers_with_it(tmp_path):
    """Killing an evaluation (not only Ctrl-C to its process group) ends its hours-long worker too, which
    would otherwise run on beside the evaluation started again in its place."""
    import subprocess
    import sys
    import time

    script = tmp_path / "evaluation.py"
    script.write_text(WORKER_OF_A_KILLED_EVALUATION)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    worker = int(parent.stdout.readline())
    parent.kill()
    parent.wait()
    status = f"/proc/{worker}/status"
    for _ in range(50):
        if not os.path.exists(status) or "State:\tZ" in open(status).read():
            break
        time.sleep(0.1)
    else:
        os.kill(worker, 9)
        raise AssertionError("the worker outlived its killed evaluation")


def test_an_evaluation_without_a_budget_gets_the_profiles_dcubed_budget():
    """The documented full-protocol command leaves --budget out: every method then gets D-Cubed's 849 (50
    evaluations of 16 candidates and a mean, none at step 0); quick names its default_budget, the baselines' 90
    (three rounds of 30: a first batch screened, 31 at 0.35 a rollout and 2 for real where it would roll out
    13; then two evaluations screened too, 17 at 0.35 and 2 for real where they would roll out 8, the first with
    a mean; 89.25 charged)."""
    from dcubed_ros.cli import default_budget
    from dcubed_ros.optim.planning import PlanRequest, dcubed_config

    assert default_budget("quick") == 90
    cfg = dcubed_config(PlanRequest(method="dcubed", profile="quick"))
    assert (cfg.restarts, cfg.eval_steps, cfg.first_batch(), cfg.screen_samples, cfg.later_batch()) == (3, 3, 2, 31, 17)
    cost = cfg.screen_cost  # optim.screen_rollout_cost
    per_round = 31 * cost + 2 + (17 * cost + 2 + 1) + (17 * cost + 2)
    assert cfg.budget() == pytest.approx(3 * per_round) and cfg.budget() <= 90
    assert default_budget("paper") == 50 * (16 + 1) - 1
