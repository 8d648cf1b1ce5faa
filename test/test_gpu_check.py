"""The prepared GPU check (bench/gpu_check.sh, bench/gpu_check.py) dry-run on the CPU at tiny sizes, and the
CUDA guards it relies on (sim/backend.py): the device-memory claim, the pool setting, the arch override."""
import json
import math
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))

import gpu_check  # noqa: E402

FAST_TEST = "test/test_tasks.py::test_unknown_task_and_goal_index_are_clear_errors"


def quiet_env(**extra):
    # one thread each: the dry run shares the machine, and torch's threads contending cost 30x per LDM step
    return dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", DCUBED_CPU_THREADS="1", **extra)


def probe_wheel(folder: Path) -> Path:
    """A minimal pure-Python wheel, standing in for the carried Taichi and dill wheels."""
    folder.mkdir()
    path = folder / "gpu_check_probe-0.1-py3-none-any.whl"
    info = "gpu_check_probe-0.1.dist-info"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("gpu_check_probe.py", "HERE = True\n")
        z.writestr(f"{info}/METADATA", "Metadata-Version: 2.1\nName: gpu-check-probe\nVersion: 0.1\n")
        z.writestr(f"{info}/WHEEL", "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\nTag: py3-none-any\n")
        z.writestr(f"{info}/RECORD", f"gpu_check_probe.py,,\n{info}/METADATA,,\n{info}/WHEEL,,\n{info}/RECORD,,\n")
    return path


@pytest.mark.slow
def test_cpu_dry_run_runs_every_stage_and_writes_one_json_and_one_table(tmp_path):
    paper_goals = ROOT / "dcubed_ros" / "data" / "goals" / "paper"
    had_paper_goals = paper_goals.exists()
    probe_wheel(tmp_path / "whl")
    out = tmp_path / "out"
    r = subprocess.run(["bash", "bench/gpu_check.sh", str(out), "--arch", "cpu", "--tiny", "--bench-batches", "1",
                        "--tests", FAST_TEST], cwd=ROOT, capture_output=True, text=True, timeout=420,
                       env=quiet_env(PYTHON=sys.executable, DCUBED_WHEELS=str(tmp_path / "whl"),
                                     DCUBED_SITE=str(tmp_path / "site")))
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert (tmp_path / "site" / "gpu_check_probe.py").is_file()  # the carried wheels were installed
    res = json.loads((out / "results.json").read_text())
    stages = res["stages"]
    assert list(stages) == list(gpu_check.STAGES)
    for name, rec in stages.items():
        assert rec["status"] == "ok", (name, rec.get("error"))
        assert rec["wall_s"] <= rec["deadline_s"] + 1, name
    assert stages["env"]["figures"]["taichi_arch"] == "cpu"
    assert stages["env"]["figures"]["scatter"] == "serial, plain adds"
    bench = [row for row in stages["bench"]["rows"] if "B" in row]
    assert {(row["profile"], row["B"]) for row in bench} == {("quick", 1), ("paper", 1)}
    assert all(row["grid"] == 16 and row["particle_substeps_per_s"] > 0 for row in bench)  # the tiny profiles
    goals = stages["goals"]["figures"]
    assert goals["finite"] and goals["goals"] == 5 and Path(goals["file"]).is_relative_to(out)
    assert paper_goals.exists() == had_paper_goals  # the package's own goals were left alone
    dc = stages["dcubed"]["figures"]
    assert dc["samples_B"] == 1 and dc["eval_steps_K"] == 2 and dc["budget_rollouts"] == 3 == dc["evaluations"]
    assert "quick" in dc["skills"] and dc["budget_note"] == "the paper's K and budget"
    assert 0.0 <= dc["normalised_improvement"] <= 1.0 and math.isfinite(dc["final_distance"])
    assert (out / "stages" / "dcubed_actions.npy").is_file()
    assert stages["tests"]["totals"]["passed"] == 1 and stages["tests"]["arch_forced"] == "cpu"
    md = (out / "results.md").read_text()
    assert md.count("| stage | figure | value |") == 1  # one table
    for name in gpu_check.STAGES:
        assert f"| {name} | status | ok |" in md
    assert "| bench | paper cpu B=1 N=300 16^3 x 4 substeps |" in md and "| dcubed | budget_rollouts | 3 |" in md


def test_a_failing_stage_is_recorded_and_the_next_stage_still_runs(tmp_path):
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "bench/gpu_check.py", str(out), "--arch", "cpu", "--tiny", "--task", "nope",
                        "--skip", "env,bench,tests"], cwd=ROOT, capture_output=True, text=True, timeout=300,
                       env=quiet_env())
    assert r.returncode == 1
    stages = json.loads((out / "results.json").read_text())["stages"]
    assert list(stages) == ["goals", "dcubed"]
    assert stages["goals"]["status"] == "failed" and "unknown task" in stages["goals"]["error"]
    assert stages["dcubed"]["status"] == "failed" and "no paper goals" in stages["dcubed"]["error"]
    assert "| goals | status | failed |" in (out / "results.md").read_text()


def test_a_stage_past_its_deadline_is_killed_with_its_children(tmp_path):
    cmd = [sys.executable, "-c", "import subprocess, sys, time; "
           "subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)']); time.sleep(60)"]
    rec = gpu_check.run_stage("sleepy", cmd, 1.0, tmp_path / "log", dict(os.environ))
    assert rec["timed_out"] and rec["wall_s"] < 10


def test_bench_rows_are_recovered_from_a_run_that_was_cut_off():
    text = ("paper cuda B= 64  N= 10000  grid=64^3  substeps=40:     80.0 ms per env step (all B)    800.0 "
            "env-steps/s   320.00 M particle-substeps/s\nTraceback (most recent call last):\n")
    (row,) = gpu_check.bench_rows_from_output(text)
    assert row["B"] == 64 and row["s_per_env_step"] == pytest.approx(0.08)
    assert row["particle_substeps_per_s"] == pytest.approx(64 * 10000 * 40 / 0.08)


def test_a_test_file_cut_off_is_counted_from_its_progress_marks():
    log = "$ python -m pytest -q test/test_x.py\n..F.s" + " " * 40 + "[ 40%]\n...E\n"
    assert gpu_check.progress_counts(log) == {"passed": 6, "failures": 1, "errors": 1, "skipped": 1, "tests": 9,
                                              "cut_off": True}


def test_device_memory_is_claimed_before_a_simulator_allocates(monkeypatch):
    from dcubed_ros.sim import backend
    from dcubed_ros.sim.diff_mpm import DiffMPM
    from dcubed_ros.sim.mpm import MPMBatch

    pool = int(backend.CUDA_POOL_GB_DEFAULT * (1 << 30))
    # the paper profile (64^3 grid, 10k particles, 13 primitives, 40 substeps): B = 64 plain and B = 16
    # differentiable environments fit the default pool, 32 differentiable ones do not
    dense, held = MPMBatch.device_bytes(64, 10000, 64, 13, 40)
    backend.check_device_memory("paper B=64", dense + held, pool, 0)
    backend.check_device_memory("paper diff B=16", DiffMPM.device_bytes(16, 10000, 64, 13, 40), pool, 0)
    with pytest.raises(backend.DeviceMemoryError, match=r"needs ~8\.\d+ GB .* set DCUBED_CUDA_MEMORY_GB to at least"):
        backend.check_device_memory("paper diff B=32", DiffMPM.device_bytes(32, 10000, 64, 13, 40), pool, 0)
    backend.check_device_memory("anything", 1 << 40, None, 0)  # the CPU: no pool, nothing to check

    # on CUDA (a pool set), a batch that does not fit is refused by its constructor, before any field exists
    monkeypatch.setattr(backend, "_POOL_BYTES", 256 << 20)
    monkeypatch.setattr(backend, "_LIVE", {})
    monkeypatch.setattr(backend, "_HELD", 0)
    with pytest.raises(backend.DeviceMemoryError, match=r"B=64 environments x 10000 particles on a 64\^3 grid"):
        MPMBatch(64, 10000, 64, 13, 40, 5e-5)
    # claims add up; a destroyed simulator gives its dense fields back but not its pointer-grid chunks
    a = backend.claim_device_memory("a", 100 << 20, 20 << 20)
    with pytest.raises(backend.DeviceMemoryError, match="0.12 GB already taken"):
        backend.claim_device_memory("b", 100 << 20)
    backend.release_device_memory(a)
    backend.claim_device_memory("b", 100 << 20)


def test_the_cuda_pool_setting(monkeypatch):
    from dcubed_ros.sim import backend

    gb = 1 << 30
    assert backend.cuda_pool_bytes(None, "") == int(backend.CUDA_POOL_GB_DEFAULT * gb)
    assert backend.cuda_pool_bytes(80 * gb, "20") == 20 * gb
    assert backend.cuda_pool_bytes(6 * gb, "") == int(0.9 * 6 * gb)  # the default never asks for the whole card
    with pytest.raises(ValueError, match="more than the card's 6.0 GB"):
        backend.cuda_pool_bytes(6 * gb, "10")
    with pytest.raises(ValueError, match="number of GB"):
        backend.cuda_pool_bytes(None, "lots")


def test_the_arch_override_replaces_the_arch_a_test_asks_for():
    code = "from dcubed_ros.sim import backend; print(backend.init('cuda'), backend.serial_scatter())"
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                       env=quiet_env(DCUBED_ARCH_OVERRIDE="cpu"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split()[-2:] == ["cpu", "True"]
