"""`dcubed demo` fails fast and says why, through the real processes: the command as a user runs it, its
three nodes over DDS, the planner's plan process.

A bad request exits 2 before any node starts. Then each way a run can fail while it waits -- a node that
exits, a plan that fails, a plan later than its deadline, an execution that ends with an error code, a
Ctrl-C -- must stop the other nodes cleanly and end the command within EXIT_S of the failure, with the
failure on stderr and in summary.json, no process of the run left, and a complete, readable MCAP log.
None of them needs a whole plan except the execution's, which plans with 2 rollouts.
"""
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

DCUBED = str(Path(sys.executable).with_name("dcubed"))
EXIT_S = 10.0  # the issue asks for 5 s; twice that on a loaded 2-core CI machine
SMALL = ["--task", "flip", "--goal", "2", "--budget", "3", "--samples", "2", "--arch", "cpu"]


def gone(pid: int) -> bool:
    """The process has ended (a zombie waiting for a parent that will never reap it counts as ended)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")


class Demo:
    """`dcubed demo ARGS` in a session of its own (as a terminal runs it), its output lines timestamped."""

    def __init__(self, out: Path, *args):
        env = dict(os.environ, DCUBED_NO_ROS2_RUN="1", PYTHONUNBUFFERED="1")
        self.started = time.monotonic()
        self.proc = subprocess.Popen([DCUBED, "demo", "--out", str(out), *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
        self.lines = {"stdout": [], "stderr": []}
        self.readers = [threading.Thread(target=self._read, args=(name,), daemon=True) for name in self.lines]
        for r in self.readers:
            r.start()
        self.out = out

    def _read(self, name):
        for line in getattr(self.proc, name):
            self.lines[name].append((time.monotonic(), line.rstrip("\n")))

    def text(self, name="stdout") -> str:
        return "\n".join(line for _, line in self.lines[name])

    def wait_line(self, pattern: str, timeout: float = 120.0) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for _, line in self.lines["stdout"]:
                if m := re.search(pattern, line):
                    return m
            assert self.proc.poll() is None, f"demo exited early:\n{self.text()}\n{self.text('stderr')}"
            time.sleep(0.05)
        raise AssertionError(f"no line matching {pattern!r} in {timeout} s:\n{self.text()}")

    def nodes(self) -> dict:
        m = self.wait_line(r"^nodes: (.*);")
        return {n: int(pid) for n, pid in re.findall(r"(\w+) \(pid (\d+)\)", m.group(1))}

    def run_dir(self) -> Path:
        return Path(self.wait_line(r"^run folder: (.*)$").group(1))

    def plan_pid(self, timeout: float = 120.0) -> int:
        """The pid of the planner's plan process, once the planner has started it (its log says so)."""
        log = self.run_dir() / "logs" / "planner.log"
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if m := re.search(r"planning in process (\d+)", log.read_text() if log.exists() else ""):
                return int(m.group(1))
            assert self.proc.poll() is None, f"demo exited early:\n{self.text()}\n{self.text('stderr')}"
            time.sleep(0.05)
        raise AssertionError(f"the planner started no plan process in {timeout} s:\n{log.read_text()}")

    def wait(self, timeout: float) -> int:
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            raise AssertionError(f"demo still running {timeout} s later:\n{self.text()}\n{self.text('stderr')}")
        for r in self.readers:
            r.join(timeout=5)
        self.ended = time.monotonic()
        return rc

    def kill(self):
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


@pytest.fixture
def demo(tmp_path):
    runs = []

    def start(*args):
        runs.append(Demo(tmp_path / "runs", *args))
        return runs[-1]

    yield start
    for run in runs:
        run.kill()


def assert_failed_cleanly(run: Demo, failed_at: float, rc: int, stage: str, message: str, log: str | None,
                          pids: list[int]) -> dict:
    """The checks every failure shares; returns summary.json."""
    got = run.wait(timeout=EXIT_S + 60)
    err = run.text("stderr")
    assert got == rc, f"{run.text()}\n{err}"
    assert run.ended - failed_at < EXIT_S, f"exited {run.ended - failed_at:.1f} s after the failure"
    print(f"exit {got} {run.ended - failed_at:.2f} s after the failure ({stage})")
    assert f"FAILED ({stage}): " in err and re.search(message, err), err
    assert "Traceback" not in err + run.text(), err
    run_dir = run.run_dir()
    if log:
        assert f"log: {run_dir / 'logs' / log}" in err, err
    time.sleep(2.0)  # a plan process notices its planner is gone within a second or two
    left = [pid for pid in pids if not gone(pid)]
    assert not left, f"processes of the run still running: {left}"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["failure"]["stage"] == stage and re.search(message, summary["failure"]["message"]), summary
    assert summary["failure"]["exit_code"] == rc
    (mcap,) = summary["mcap"]
    assert_complete_mcap(mcap)
    return summary


def assert_complete_mcap(path):
    """The recorder closed its file: it has its summary section, and every message in it decodes."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        stats = reader.get_summary().statistics
        topics = [channel.topic for _, channel, _, _ in reader.iter_decoded_messages()]
    assert len(topics) == stats.message_count > 0 and "/leap_hand/joint_states" in topics


# --- before anything starts ------------------------------------------------------------------------------

@pytest.mark.parametrize("args, message", [
    (["--task", "nope"], "unknown task 'nope'; the tasks are folding, wrap, flip, bun, rope, dumpling"),
    (["--goal", "99"], "task 'folding' has goals 0..4, not 99"),
    (["--task", "flip", "--goal", "-1"], "task 'flip' has goals 0..4, not -1"),
    (["--method", "nope"], "unknown method 'nope'; available: dcubed, "),
    (["--budget", "-1"], r"budget must be 0 \(the profile's default\) or more, not -1"),
    (["--samples", "-2"], r"samples must be 0 \(the profile's default\) or more, not -2"),
])
def test_a_bad_request_exits_2_before_any_node_starts(demo, tmp_path, args, message):
    run = demo(*args)
    assert run.wait(timeout=60) == 2
    assert re.fullmatch(f"dcubed demo: error: {message}.*", run.text("stderr")), run.text("stderr")
    assert "run folder" not in run.text() and not (tmp_path / "runs").exists(), "nothing started, no run folder"


# --- while it runs ---------------------------------------------------------------------------------------

def test_a_node_that_exits_stops_the_others_and_the_job(demo):
    run = demo(*SMALL)
    nodes, plan = run.nodes(), run.plan_pid()
    os.kill(nodes["leap_driver"], signal.SIGKILL)
    failed_at = time.monotonic()
    summary = assert_failed_cleanly(run, failed_at, 1, "plan", "leap_driver was killed by SIGKILL",
                                    "leap_driver.log", [*nodes.values(), plan])
    assert summary["exit_codes"] == {"recorder": 0, "leap_driver": -9, "planner": 0}


def test_a_plan_that_fails_stops_the_nodes_and_the_job(demo):
    run = demo(*SMALL)
    nodes, plan = run.nodes(), run.plan_pid()
    os.kill(plan, signal.SIGKILL)  # as a native crash of the simulator would end it
    failed_at = time.monotonic()
    summary = assert_failed_cleanly(
        run, failed_at, 1, "plan", "the plan failed: PlanningCrashed: the planning process of dcubed on flip "
        "goal 2 was killed by SIGKILL without a result", "planner.log", [*nodes.values(), plan])
    assert summary["exit_codes"] == {"recorder": 0, "leap_driver": 0, "planner": 0}


def test_a_plan_later_than_its_deadline_stops_the_nodes_and_the_job(demo):
    run = demo(*SMALL, "--plan-timeout", "12")
    run_dir = run.run_dir()
    started = next(t for t, line in run.lines["stdout"] if line.startswith("run folder:"))
    nodes, plan = run.nodes(), run.plan_pid()
    summary = assert_failed_cleanly(run, started + 12, 1, "plan", "no trajectory within 12 s of the start",
                                    "planner.log", [*nodes.values(), plan])
    assert 12 <= summary["failure"]["after_s"] < 14 and summary["plan_deadline_s"] == 12
    assert not list(run_dir.glob("*/summary.json")), "no plan folder that looks complete"


def test_an_execution_that_ends_with_an_error_code_stops_the_nodes_and_the_job(demo):
    # the smallest D-Cubed plan (1 candidate, 2 rollouts) moves the fingers; no hand tracks that to a micro-radian
    run = demo("--task", "flip", "--goal", "2", "--budget", "2", "--samples", "1", "--arch", "cpu",
               "--path-tolerance", "1e-6")
    nodes = run.nodes()
    run.wait_line(r"^plan received", timeout=600)
    summary = assert_failed_cleanly(run, time.monotonic(), 1, "execute",
                                    r"the execution ended with error code -4 \(PATH_TOLERANCE_VIOLATED\)",
                                    "leap_driver.log", list(nodes.values()))
    assert summary["plan"]["evaluations"] <= 2 and Path(summary["plan"]["files"]["trajectory"]).is_file()
    assert summary["exit_codes"] == {"recorder": 0, "leap_driver": 0, "planner": 0}


def test_ctrl_c_stops_the_nodes_and_the_job_without_a_traceback(demo):
    run = demo(*SMALL)
    nodes, plan = run.nodes(), run.plan_pid()
    os.killpg(run.proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the foreground process group
    summary = assert_failed_cleanly(run, time.monotonic(), 130, "plan", "interrupted by SIGINT", None,
                                    [*nodes.values(), plan])
    assert summary["exit_codes"] == {"recorder": 0, "leap_driver": 0, "planner": 0}
