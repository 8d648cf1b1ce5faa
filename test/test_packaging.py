"""dcubed_ros as a ROS 2 package: the ament-index layout of the venv install (what `ros2 run` needs), the
node launchers, the parameter files, and a real `colcon build` of dcubed_ros + dcubed_msgs."""
import glob
import os
import shutil
import subprocess
import sys

import pytest
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PREFIX = sys.prefix  # the venv made by `make setup`, which is also the ROS prefix of the wheels
NODES = ("planner", "leap_driver", "recorder", "replay")
# What `colcon build` needs of the dcubed_ros package (not .venv, .git, build outputs or other tooling).
PACKAGE_ITEMS = ("package.xml", "setup.py", "setup.cfg", "resource", "scripts", "config", "dcubed_ros")
COPY_IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", ".pytest_cache")


@pytest.fixture
def ament_prefix(monkeypatch):
    """AMENT_PREFIX_PATH = the venv prefix, as `ros2 run` would see it."""
    monkeypatch.setenv("AMENT_PREFIX_PATH", PREFIX)
    return PREFIX


def _ros2_run_candidates(prefix, package):
    """The executables `ros2 run <package> <exe>` chooses from: every executable file under
    <prefix>/lib/<package>/, skipping dot folders (as ros2pkg's get_executable_paths does)."""
    found = []
    for dirpath, dirnames, filenames in os.walk(os.path.join(prefix, "lib", package)):
        dirnames[:] = [d for d in dirnames if not d.startswith(".")]
        found += [os.path.join(dirpath, f) for f in filenames if os.access(os.path.join(dirpath, f), os.X_OK)]
    return found


def _bare_env(**extra):
    """The environment of a fresh shell that has not activated or sourced anything."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME", "AMENT_PREFIX_PATH", "CMAKE_PREFIX_PATH",
                        "COLCON_PREFIX_PATH", "LD_LIBRARY_PATH", "_ROS_WHEELS_BOOTSTRAP_COMPLETE")}
    env["PATH"] = "/usr/local/bin:/usr/bin:/bin"
    env.update(extra)
    return env


# --- the venv install -------------------------------------------------------------------------------------

def test_ament_index_finds_both_packages_in_the_venv(ament_prefix):
    from ament_index_python.packages import get_package_prefix, get_package_share_directory
    from ament_index_python.resources import get_resource

    assert os.path.realpath(get_package_prefix("dcubed_ros")) == os.path.realpath(ament_prefix)
    assert os.path.realpath(get_package_prefix("dcubed_msgs")) == os.path.realpath(ament_prefix)
    share = get_package_share_directory("dcubed_ros")
    with open(os.path.join(share, "package.xml")) as installed, open(os.path.join(ROOT, "package.xml")) as src:
        assert installed.read() == src.read(), "share/dcubed_ros/package.xml is stale: run `make setup`"
    for node in NODES:
        with open(os.path.join(share, "config", node + ".yaml")) as installed, \
                open(os.path.join(ROOT, "config", node + ".yaml")) as src:
            assert installed.read() == src.read(), f"installed config/{node}.yaml is stale: run `make setup`"
    interfaces, _ = get_resource("rosidl_interfaces", "dcubed_msgs")
    for name in ("msg/OptimisationProgress", "action/Plan", "action/ExecuteTrajectory"):
        assert name + ".idl" in interfaces.split()


@pytest.mark.parametrize("node", NODES)
def test_ros2_run_finds_node_launcher(ament_prefix, node, tmp_path):
    from ament_index_python.packages import get_package_prefix

    prefix = get_package_prefix("dcubed_ros")
    matches = [p for p in _ros2_run_candidates(prefix, "dcubed_ros") if os.path.basename(p) == node]
    assert matches == [os.path.join(prefix, "lib", "dcubed_ros", node)]
    # Run it as ros2run would, from a shell with nothing activated, outside the source tree.
    proc = subprocess.run([matches[0], "--help"], cwd=tmp_path, env=_bare_env(AMENT_PREFIX_PATH=prefix),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"usage: {node}"), proc.stdout
    assert len(proc.stdout.split()) > 20  # the description is there


def test_launcher_uses_python3_from_path_outside_a_venv(tmp_path):
    """In a prefix with no bin/python3 (a colcon install tree) the launcher runs python3 from PATH."""
    prefix = tmp_path / "install" / "dcubed_ros"
    (prefix / "lib" / "dcubed_ros").mkdir(parents=True)
    launcher = prefix / "lib" / "dcubed_ros" / "planner"
    shutil.copy2(os.path.join(ROOT, "scripts", "planner"), launcher)
    assert os.access(launcher, os.X_OK)
    env = _bare_env(PATH=os.path.join(PREFIX, "bin") + ":/usr/local/bin:/usr/bin:/bin")
    proc = subprocess.run([str(launcher), "--help"], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: planner"), proc.stdout


@pytest.mark.parametrize("node", NODES)
def test_console_script_help(node, tmp_path):
    script = os.path.join(PREFIX, "bin", node)
    proc = subprocess.run([script, "--help"], cwd=tmp_path, env=_bare_env(), capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"usage: {node}"), proc.stdout


@pytest.mark.parametrize("node", NODES)
def test_parameter_file_loads_in_rclpy(node):
    """config/<node>.yaml is a ROS 2 parameter file that rcl parses, with the values it says."""
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    path = os.path.join(ROOT, "config", node + ".yaml")
    with open(path) as f:
        data = yaml.safe_load(f)
    assert list(data) == [node] and list(data[node]) == ["ros__parameters"]
    expected = data[node]["ros__parameters"]

    context = Context()
    rclpy.init(args=["test", "--ros-args", "--params-file", path], context=context)
    try:
        ros_node = Node(node, context=context)
        for name, value in expected.items():
            if value == []:
                # rcl reads an empty YAML list as "not set": a node declares such a parameter with its
                # type (here a string array) and reads None as "empty".
                declared = ros_node.declare_parameter(name, Parameter.Type.STRING_ARRAY)
                assert declared.value is None, name
            else:
                declared = ros_node.declare_parameter(name, Parameter.Type.from_parameter_value(value))
                assert declared.value == value, name
        ros_node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


# --- colcon ---------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_colcon_build_and_run_from_install_tree(tmp_path):
    ws = tmp_path / "ws"
    for item in PACKAGE_ITEMS:
        source, target = os.path.join(ROOT, item), ws / "src" / "dcubed_ros" / item
        if os.path.isdir(source):
            shutil.copytree(source, target, ignore=COPY_IGNORE)
        else:
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)
    shutil.copytree(os.path.join(ROOT, "msg_defs"), ws / "src" / "dcubed_msgs", ignore=COPY_IGNORE)

    # The venv plays the part of /opt/ros/jazzy (see shared/reference/ros.md, "colcon").
    venv_bin = os.path.join(PREFIX, "bin")
    build_env = _bare_env(PATH=venv_bin + ":/usr/local/bin:/usr/bin:/bin", AMENT_PREFIX_PATH=PREFIX,
                          CMAKE_PREFIX_PATH=PREFIX, COLCON_HOME=str(tmp_path / "colcon_home"))
    proc = subprocess.run([os.path.join(venv_bin, "colcon"), "build", "--base-paths", "src",
                           "--cmake-args", "-DBUILD_TESTING=OFF"],
                          cwd=ws, env=build_env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    assert "Summary: 2 packages finished" in proc.stdout, proc.stdout[-4000:]

    install = ws / "install"
    for package in ("dcubed_ros", "dcubed_msgs"):
        assert (install / package / "share" / "ament_index" / "resource_index" / "packages" / package).is_file()
        assert (install / package / "share" / package / "package.xml").is_file()
    for node in NODES:
        exe = install / "dcubed_ros" / "lib" / "dcubed_ros" / node
        assert exe.is_file() and os.access(exe, os.X_OK), exe

    # What `source install/setup.bash` would set.
    site_packages = sorted(glob.glob(str(install / "*" / "lib" / "python3*" / "site-packages")))
    assert len(site_packages) == 2, site_packages
    run_env = _bare_env(PATH=venv_bin + ":/usr/local/bin:/usr/bin:/bin",
                        PYTHONPATH=os.pathsep.join(site_packages),
                        LD_LIBRARY_PATH=str(install / "dcubed_msgs" / "lib"),
                        AMENT_PREFIX_PATH=os.pathsep.join(str(install / p) for p in ("dcubed_ros", "dcubed_msgs")))
    proc = subprocess.run([str(install / "dcubed_ros" / "lib" / "dcubed_ros" / "planner"), "--help"],
                          cwd=tmp_path, env=run_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: planner"), proc.stdout

    # The install tree's copies are the ones used, not the venv's editable source tree.
    probe = ("import dcubed_ros.nodes.planner as p, dcubed_msgs.action as a; "
             "from ament_index_python.packages import get_package_prefix as g; "
             "print(p.__file__); print(a.__file__); print(g('dcubed_ros')); print(g('dcubed_msgs'))")
    proc = subprocess.run(["python3", "-c", probe], cwd=tmp_path, env=run_env, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    for line in proc.stdout.split():
        assert line.startswith(str(install)), proc.stdout
