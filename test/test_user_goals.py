"""Goals from outside the benchmark: a mesh sampled through its volume or a point cloud, placed in a task's
frame and stored under a name in the user data folder; bad files and clouds are clear errors that store
nothing; a Plan request names exactly one kind of goal; a PointCloud2 becomes the goal cloud."""
import re

import numpy as np
import pytest
import trimesh

from dcubed_ros import cli
from dcubed_ros.optim.planning import InvalidRequest, PlanRequest, check_request
from dcubed_ros.sim import user_goals
from dcubed_ros.sim.tasks import build_scene, get_task


@pytest.fixture(autouse=True)
def data_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("DCUBED_DATA_DIR", str(tmp_path / "data"))
    return tmp_path / "data"


def test_a_mesh_is_sampled_through_its_volume_and_placed_on_the_dough(tmp_path, capsys):
    mesh = trimesh.creation.box(extents=(120.0, 40.0, 80.0))  # millimetres, centred at the origin
    mesh.export(tmp_path / "block.stl")
    assert cli.main(["goals", "import", str(tmp_path / "block.stl"), "--task", "folding", "--name", "block",
                     "--scale", "0.001", "--offset", "0", "0.02", "0"]) == 0
    goal = user_goals.load_named_goal("folding", "block")
    start = build_scene(get_task("folding"), "quick").particles
    assert goal.shape == (len(start), 3)
    # through the volume, not on the surface: uniform inside the box, its extent the mesh's scaled
    extent = goal.max(0) - goal.min(0)
    assert extent == pytest.approx([0.12, 0.04, 0.08], abs=0.006)
    inner = np.abs(goal - goal.mean(0)) < 0.25 * np.array([0.12, 0.04, 0.08])
    assert 0.08 < np.mean(inner.all(1)) < 0.2  # (1/2)^3 = 0.125 of a uniform box's points
    assert goal.mean(0) == pytest.approx(start.mean(0) + [0, 0.02, 0], abs=2e-3)
    assert cli.main(["goals", "list"]) == 0 and "block" in capsys.readouterr().out
    # a Plan request by that name checks; one that names two kinds of goal does not
    check_request(PlanRequest("folding", goal_name="block"))
    with pytest.raises(InvalidRequest, match="not both"):
        check_request(PlanRequest("folding", goal_name="block", goal_points=goal))
    with pytest.raises(InvalidRequest, match="goal index 2 or a goal name"):
        check_request(PlanRequest("folding", 2, goal_name="block"))
    with pytest.raises(InvalidRequest, match="no goal named 'nope'.*imported: block"):
        check_request(PlanRequest("folding", goal_name="nope"))


@pytest.mark.parametrize("make,message", [
    (lambda p: trimesh.Trimesh(trimesh.creation.icosphere().vertices, trimesh.creation.icosphere().faces[10:])
     .export(p / "open.stl"), "open mesh"),
    (lambda p: (p / "empty.obj").write_text("# nothing\n"), "empty mesh|not a readable mesh"),
    (lambda p: np.save(p / "nan.npy", np.full((500, 3), np.nan)), "NaN"),
    (lambda p: np.save(p / "few.npy", np.full((50, 3), 0.5)), "50 points; a goal needs at least 100"),
    (lambda p: np.save(p / "flat.npy", np.ones(30)), r"shaped \(N, 3\)"),
    (lambda p: (p / "notes.txt").write_text("hi"), "give a mesh"),
])
def test_bad_goal_files_are_clear_errors_and_store_nothing(tmp_path, data_dir, capsys, make, message):
    make(tmp_path)
    (file,) = [f for f in tmp_path.iterdir() if f.is_file()]
    assert cli.main(["goals", "import", str(file), "--task", "folding", "--name", "bad"]) == 2
    err = capsys.readouterr().err
    assert str(file) in err and re.search(message, err), err
    assert user_goals.list_goals() == [] and not (data_dir / "goals" / "folding" / "bad.npy").exists()


def test_a_cloud_outside_the_domain_is_refused_as_given_and_fits_when_placed(tmp_path):
    cloud = np.random.default_rng(0).normal(0.0, 0.01, (400, 3))  # around the origin: below the floor
    np.save(tmp_path / "c.npy", cloud)
    with pytest.raises(user_goals.GoalError, match="outside the simulator's domain"):
        user_goals.import_goal(tmp_path / "c.npy", "wrap", "c", as_is=True)
    path = user_goals.import_goal(tmp_path / "c.npy", "wrap", "c")  # centred on the dough: inside
    np.testing.assert_allclose(np.load(path) - np.load(path).mean(0), cloud - cloud.mean(0), atol=1e-6)
    with pytest.raises(InvalidRequest, match="NaN"):
        check_request(PlanRequest("wrap", goal_points=np.full((200, 3), np.nan)))
    with pytest.raises(ValueError, match="goal name"):
        user_goals.import_goal(tmp_path / "c.npy", "wrap", "../escape")


def test_a_pointcloud2_message_becomes_the_goal_cloud():
    from sensor_msgs.msg import PointCloud2, PointField

    pts = np.random.default_rng(1).uniform(0.2, 0.6, (300, 3)).astype(np.float32)
    fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1) for i, n in enumerate("xyz")]
    rgb = np.zeros((300, 1), np.float32)  # an extra field the goal ignores
    msg = PointCloud2(height=1, width=300, fields=fields + [PointField(name="rgb", offset=12, datatype=7, count=1)],
                      is_bigendian=False, point_step=16, row_step=16 * 300,
                      data=np.concatenate([pts, rgb], 1).tobytes(), is_dense=True)
    np.testing.assert_array_equal(user_goals.cloud_from_pointcloud2(msg), pts.astype(np.float64))
    assert user_goals.cloud_from_pointcloud2(PointCloud2()) is None  # an empty message: no cloud given
    with pytest.raises(user_goals.GoalError, match="lacks z"):
        user_goals.cloud_from_pointcloud2(PointCloud2(height=1, width=300, fields=fields[:2], point_step=8,
                                                      data=pts[:, :2].tobytes()))
