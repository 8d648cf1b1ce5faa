"""Shared test set-up: ROS 2 isolation for the whole run, and fixtures for rclpy tests.

The environment is set at import of this file, before any test module imports rclpy (rcl reads these
variables at ``rclpy.init``), and child processes started by the tests inherit it:

* ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``: discovery traffic stays on this machine;
* ``ROS_DOMAIN_ID``: one per run (1..101, from the pid), so parallel runs and a live ROS graph on the
  same machine do not see each other's nodes (``DCUBED_TEST_ROS_DOMAIN_ID`` chooses one by hand);
* ``ROS_LOCALHOST_ONLY`` removed (deprecated, and it would override the range);
* ``ROS_LOG_DIR``: a temporary folder, removed after a passing run, kept (and named) after a failure;
* ``FASTRTPS_DEFAULT_PROFILES_FILE``: a Fast DDS profile with fast initial announcements, which makes
  discovery between two processes take ~0.1 s instead of sometimes 2 s.
"""
import os
import shutil
import subprocess
import sys
import tempfile
import time

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))

ROS_DOMAIN_ID = int(os.environ.get("DCUBED_TEST_ROS_DOMAIN_ID") or 1 + os.getpid() % 101)
ROS_LOG_DIR = tempfile.mkdtemp(prefix="dcubed-test-roslog-")

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ["ROS_DOMAIN_ID"] = str(ROS_DOMAIN_ID)
os.environ.pop("ROS_LOCALHOST_ONLY", None)
os.environ.pop("ROS_STATIC_PEERS", None)
os.environ["ROS_LOG_DIR"] = ROS_LOG_DIR
os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = os.path.join(HERE, "fastdds_fast_discovery.xml")
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: takes more than a few seconds (still run by default; "
                                       "deselect with -m 'not slow')")
    # lark (imported by the rosidl Python packages) uses modules deprecated since Python 3.11.
    config.addinivalue_line("filterwarnings", "ignore:module 'sre_:DeprecationWarning")


def pytest_report_header(config):
    return (f"ROS isolation: ROS_DOMAIN_ID={ROS_DOMAIN_ID}, ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, "
            f"ROS_LOG_DIR={ROS_LOG_DIR}")


def pytest_sessionfinish(session, exitstatus):
    if exitstatus == 0:
        shutil.rmtree(ROS_LOG_DIR, ignore_errors=True)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if exitstatus != 0 and os.path.isdir(ROS_LOG_DIR):
        terminalreporter.write_line(f"ROS logs of this run: {ROS_LOG_DIR}")


# --- rclpy fixtures --------------------------------------------------------------------------------------

@pytest.fixture
def ros_context():
    """An initialised rclpy Context of its own (not the global one), shut down after the test."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context)
    yield context
    if context.ok():
        rclpy.shutdown(context=context)


@pytest.fixture
def executor(ros_context):
    """A SingleThreadedExecutor on ``ros_context``; nodes made by ``make_node`` are added to it."""
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=ros_context)
    yield ex
    ex.shutdown()


@pytest.fixture
def make_node(ros_context, executor):
    """``make_node(name, **kwargs)``: a Node in ``ros_context``, added to ``executor``, destroyed after."""
    from rclpy.node import Node

    nodes = []

    def make(name, **kwargs):
        node = Node(name, context=ros_context, **kwargs)
        executor.add_node(node)
        nodes.append(node)
        return node

    yield make
    for node in nodes:
        executor.remove_node(node)
        node.destroy_node()


def spin_until(executor, predicate, timeout=10.0, period=0.01):
    """Spin ``executor`` until ``predicate()`` is true; return its last value (falsy on timeout)."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value or time.monotonic() >= deadline:
            return value
        executor.spin_once(timeout_sec=period)


@pytest.fixture(name="spin_until")
def spin_until_fixture(executor):
    """``spin_until(predicate, timeout=10.0)`` on the test's executor."""
    return lambda predicate, timeout=10.0: spin_until(executor, predicate, timeout)


@pytest.fixture
def python_child():
    """``python_child(code, *args)``: run ``code`` in a child ``sys.executable`` (it inherits the ROS
    isolation above); the child is terminated, then killed, at the end of the test. Its stdout and
    stderr go to a file, shown by ``child.output()``."""
    children = []

    def start(code, *args):
        log = tempfile.TemporaryFile(mode="w+")
        proc = subprocess.Popen([sys.executable, "-c", code, *args], stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, text=True)

        def output():
            log.seek(0)
            return log.read()

        proc.output = output
        children.append((proc, log))
        return proc

    yield start
    for proc, log in children:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        log.close()


# --- the simulated LEAP hand bus ---------------------------------------------------------------------------

@pytest.fixture
def bus():
    """A fresh simulated hand (16 motors) registered under a unique `sim:` port name (``bus.port_name``)."""
    import uuid

    from dcubed_ros.bus.sim_bus import SimBus, register_bus, unregister_bus

    bus = SimBus()
    name = "test_" + uuid.uuid4().hex[:8]
    bus.port_name = register_bus(name, bus)
    yield bus
    unregister_bus(name)


@pytest.fixture(scope="module")
def play():
    """The quick profile's play dataset and its train / held-out split (the skill models' tests)."""
    from dcubed_ros.skills.settings import skills_profile
    from dcubed_ros.skills.train import load_play_data, split_data

    cfg = skills_profile("quick")
    data = load_play_data(cfg)
    train, held = split_data(cfg, data)
    return data, train, held
