"""Parameters as a user types them on the command line (`--ros-args -p name:=value`): a number comes as an
integer or a float, whichever the user wrote, and a typo comes as a string. Every node takes either kind of
number, and stops on a wrong one with its name, its value and what it takes -- no traceback, no log file
opened, no bus touched."""
import math
import signal
import subprocess
import sys
import time

import pytest

from dcubed_ros.nodes.parameters import ParameterError, coerce


def test_each_value_comes_back_as_its_defaults_type_or_is_refused_by_name():
    assert coerce("rate", 2, 1.0) == 2.0 and isinstance(coerce("rate", 2, 1.0), float)
    assert coerce("kp", 600.0, 1) == 600 and isinstance(coerce("kp", 600.0, 1), int)
    assert coerce("goal", 3, "") == "3"  # a goal name given as a number
    assert coerce("topics", ("/a", "/b"), ["/x"]) == ["/a", "/b"]
    for name, value, default, takes in [("kp", 600.5, 1, "an integer"), ("rate", "fast", 1.0, "a finite number"),
                                        ("rate", math.nan, 1.0, "a finite number"), ("loop", 1, False, "true or false"),
                                        ("budget", True, 0, "an integer"), ("task", True, "folding", "a string")]:
        with pytest.raises(ParameterError) as e:
            coerce(name, value, default)
        assert f"parameter '{name}' is {value!r}" in str(e.value) and takes in str(e.value)


def _node(name, *args, timeout=60):
    return subprocess.run([sys.executable, "-m", f"dcubed_ros.nodes.{name}", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.parametrize("node, args, parameter", [
    ("planner", ["--no-plan-on-start"], "budget:=abc"),
    ("leap_driver", ["--port", "sim:"], "control_rate_hz:=fast"),
    ("leap_driver", ["--port", "sim:"], "kp:=600.5"),
    ("recorder", [], "depth:=deep"),
    ("replay", [], "rate:=fast"),
])
def test_a_mistyped_parameter_stops_the_node_with_its_name_and_leaves_nothing(node, args, parameter, tmp_path):
    if node == "recorder":
        args = ["--output-dir", str(tmp_path)]
    proc = _node(node, *args, "--ros-args", "-p", parameter)
    name, value = parameter.split(":=")
    assert proc.returncode != 0, proc.stdout + proc.stderr
    assert f"{node}: parameter '{name}' is {value if value[0].isdigit() else repr(value)} " in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    assert not any(tmp_path.rglob("*.mcap"))  # the recorder opened no log


def test_an_integer_where_a_float_is_due_is_taken(tmp_path):
    """`-p coupled_hands:=1` (an integer) for the planner's float parameter: the node comes up with it."""
    proc = subprocess.Popen([sys.executable, "-m", "dcubed_ros.nodes.planner", "--no-plan-on-start",
                             "--output-dir", str(tmp_path), "--ros-args", "-p", "coupled_hands:=1",
                             "-p", "step_duration_s:=1"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines, deadline = [], time.monotonic() + 90
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "planner up" in line:
                break
        assert any("planner up" in line for line in lines), "".join(lines)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
