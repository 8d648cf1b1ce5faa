"""Goals from outside the benchmark: a user's mesh (.ply / .obj / .stl, sampled through its volume) or point
cloud (.npy / .ply, used as given), placed in a task's frame and stored in the user data folder beside the
shipped goals, under a name the planner and the Plan action accept.

    dcubed goals import bowl.stl --task folding --name bowl --scale 0.002 [--offset 0 0.05 0] [--as-is]
    dcubed goals list

Placement: by default the goal's centroid goes to the task's start shape's centroid (then `offset` is added), so
a shape of the dough's size lands where the dough is; `as_is` keeps the coordinates (already in the task
frame, sim units: the unit cube, floor at y = bound / n_grid). `scale` is applied about the centroid first.

The folder: $DCUBED_DATA_DIR, else $XDG_DATA_HOME/dcubed_ros, else ~/.local/share/dcubed_ros; each goal is
goals/<task>/<name>.npy (float32 (N, 3)) with <name>.json (where it came from and how it was placed).
"""
from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path

import numpy as np

MIN_POINTS = 100
MESH_SUFFIXES = (".ply", ".obj", ".stl")
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class GoalError(ValueError):
    """A goal that cannot be used; the message says what is wrong with which file or cloud."""


def data_dir() -> Path:
    if os.environ.get("DCUBED_DATA_DIR"):
        return Path(os.environ["DCUBED_DATA_DIR"])
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "dcubed_ros"


def goal_path(task: str, name: str) -> Path:
    return data_dir() / "goals" / task / f"{name}.npy"


def domain(profile: str = "quick") -> tuple[float, float]:
    """The box particles can be in: inside the simulator's walls (bound cells thick) of the unit cube."""
    from .. import config

    cfg = config.profile(profile)["sim"]
    wall = cfg["bound"] / cfg["n_grid"]
    return wall, 1.0 - wall


def check_goal_cloud(points, what: str = "goal", profile: str = "quick") -> np.ndarray:
    """A goal cloud as float32 (N, 3): finite, at least MIN_POINTS, every point inside the domain; else GoalError."""
    a = np.asarray(points, dtype=np.float64)
    if a.ndim != 2 or a.shape[-1] != 3:
        raise GoalError(f"{what}: a point cloud is shaped (N, 3), this one {a.shape}")
    bad = int(np.sum(~np.all(np.isfinite(a), axis=1)))
    if bad:
        raise GoalError(f"{what}: {bad} of its {len(a)} points have NaN or infinite coordinates")
    if len(a) < MIN_POINTS:
        raise GoalError(f"{what}: {len(a)} points; a goal needs at least {MIN_POINTS}")
    lo, hi = domain(profile)
    outside = int(np.sum(np.any((a < lo) | (a > hi), axis=1)))
    if outside:
        raise GoalError(f"{what}: {outside} of its {len(a)} points lie outside the simulator's domain "
                        f"[{lo:.4f}, {hi:.4f}]^3 (task frame, sim units): scale or offset it (bounds of the cloud: "
                        f"{np.round(a.min(0), 3).tolist()} .. {np.round(a.max(0), 3).tolist()})")
    return a.astype(np.float32)


def inside_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Which points lie inside a closed triangle mesh: the generalised winding number (the solid angle the
    surface subtends, over 4 pi) is 1 inside and 0 outside, for any consistently oriented closed mesh."""
    tri = vertices[faces]  # (F, 3, 3)
    out = np.zeros(len(points), bool)
    for s in range(0, len(points), chunk):
        r = tri[None] - points[s:s + chunk, None, None, :]  # (P, F, 3, 3)
        a, b, c = r[..., 0, :], r[..., 1, :], r[..., 2, :]
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        den = la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc + np.einsum("pfi,pfi->pf", b, c) * la \
            + np.einsum("pfi,pfi->pf", c, a) * lb
        winding = np.arctan2(det, den).sum(axis=1) / (2 * np.pi)
        out[s:s + chunk] = np.abs(winding) > 0.5
    return out


def sample_mesh_volume(path, n: int, seed: int = 0) -> np.ndarray:
    """n points uniformly through the volume of a closed mesh file (rejection sampling in its bounding box)."""
    import trimesh

    try:
        mesh = trimesh.load(str(path), force="mesh")
    except Exception as e:  # noqa: BLE001
        raise GoalError(f"{path}: not a readable mesh ({type(e).__name__}: {e})") from None
    if len(mesh.faces) == 0:
        raise GoalError(f"{path}: an empty mesh (no faces)")
    if not mesh.is_watertight:
        raise GoalError(f"{path}: an open mesh ({len(mesh.faces)} faces, not watertight): it has no volume to "
                        f"sample; close its holes, or give a point cloud (.npy)")
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)
    lo, hi = v.min(0), v.max(0)
    rng, found = np.random.default_rng(seed), []
    fill = max(abs(float(mesh.volume)) / float(np.prod(np.maximum(hi - lo, 1e-12))), 1e-3)
    while sum(len(p) for p in found) < n:
        cand = rng.uniform(lo, hi, (int(1.3 * (n - sum(len(p) for p in found)) / fill) + 64, 3))
        found.append(cand[inside_mesh(cand, v, f)])
        if len(found) > 50:
            raise GoalError(f"{path}: sampling its volume found almost no inside points (a degenerate mesh?)")
    return np.concatenate(found)[:n]


def read_cloud(path) -> np.ndarray:
    """A point cloud file: .npy (N, 3), or a .ply of vertices only (no faces)."""
    path = Path(path)
    if path.suffix == ".npy":
        try:
            return np.load(path, allow_pickle=False)
        except Exception as e:  # noqa: BLE001
            raise GoalError(f"{path}: not a readable .npy array ({type(e).__name__}: {e})") from None
    import trimesh

    try:
        cloud = trimesh.load(str(path))
    except Exception as e:  # noqa: BLE001
        raise GoalError(f"{path}: not a readable .ply ({type(e).__name__}: {e})") from None
    return np.asarray(cloud.vertices)


def import_goal(path, task: str, name: str, scale: float = 1.0, offset=(0.0, 0.0, 0.0), as_is: bool = False,
                profile: str = "quick", seed: int = 0) -> Path:
    """Make a goal of `path` for `task` and store it as `name` (see the module doc); returns its .npy path.
    Raises GoalError (what is wrong, and with which file) and stores nothing then."""
    from .tasks import build_scene, get_task

    path = Path(path)
    spec = get_task(task)
    if not NAME.match(name):
        raise GoalError(f"goal name {name!r}: letters, digits, '_', '-' and '.', at most 64, not starting with "
                        f"a punctuation mark")
    if not path.is_file():
        raise GoalError(f"{path}: no such file")
    start = build_scene(spec, profile).particles
    is_mesh = path.suffix.lower() in MESH_SUFFIXES and not (path.suffix.lower() == ".ply" and _ply_has_no_faces(path))
    if is_mesh:
        points, kind = sample_mesh_volume(path, len(start), seed), "mesh volume"
    elif path.suffix.lower() in (".npy", ".ply"):
        points, kind = read_cloud(path), "point cloud"
    else:
        raise GoalError(f"{path}: give a mesh (.ply, .obj, .stl) or a point cloud (.npy, .ply)")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[-1] != 3:
        raise GoalError(f"{path}: a point cloud is shaped (N, 3), this one {points.shape}")
    if not np.all(np.isfinite(points)):
        check_goal_cloud(points, str(path), profile)  # says how many are not finite
    centre = points.mean(0)
    points = centre + float(scale) * (points - centre)
    if not as_is:
        points = points - points.mean(0) + start.mean(0)
    points = check_goal_cloud(points + np.asarray(offset, dtype=np.float64), str(path), profile)
    out = goal_path(task, name)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".partial.npy")
    np.save(tmp, points)
    meta = {"task": task, "name": name, "source": str(path.resolve()), "kind": kind, "points": len(points),
            "scale": float(scale), "offset": [float(v) for v in offset], "placed": "as given" if as_is else
            "centroid on the task's start shape", "imported": time.strftime("%Y-%m-%dT%H:%M:%S")}
    out.with_suffix(".json").write_text(json.dumps(meta, indent=1))
    os.replace(tmp, out)
    return out


def _ply_has_no_faces(path) -> bool:
    head = Path(path).read_bytes()[:4096].split(b"end_header")[0]
    return b"element face" not in head or b"element face 0" in head


def list_goals(task: str | None = None) -> list[dict]:
    """The imported goals (of one task, or all): their metadata, path included."""
    root = data_dir() / "goals"
    out = []
    for npy in sorted(root.glob(f"{task or '*'}/*.npy")):
        if npy.name.endswith(".partial.npy"):
            continue
        meta = json.loads(npy.with_suffix(".json").read_text()) if npy.with_suffix(".json").is_file() else {}
        out.append({"task": npy.parent.name, "name": npy.stem, "path": str(npy), **meta})
    return out


def load_named_goal(task: str, name: str, profile: str = "quick") -> np.ndarray:
    path = goal_path(task, name)
    if not path.is_file():
        known = ", ".join(g["name"] for g in list_goals(task)) or "none"
        raise GoalError(f"no goal named {name!r} for task {task!r} in {path.parent} (imported: {known}; "
                        f"`dcubed goals import FILE --task {task} --name {name}` makes one)")
    return check_goal_cloud(np.load(path), str(path), profile)


POINTFIELD_TYPES = {7: "f4", 8: "f8"}  # sensor_msgs/PointField FLOAT32, FLOAT64


def cloud_from_pointcloud2(msg) -> np.ndarray | None:
    """The x, y, z of a sensor_msgs/PointCloud2 (any object with its fields) as (N, 3) float64; None for an
    empty message (no points: no cloud given). GoalError when it has no float x, y and z fields."""
    n = int(msg.width) * int(msg.height)
    if n == 0 and not msg.fields:
        return None
    fields = {f.name: f for f in msg.fields}
    missing = [k for k in "xyz" if k not in fields or int(fields[k].datatype) not in POINTFIELD_TYPES]
    if missing:
        raise GoalError(f"the goal cloud (PointCloud2) needs float32 or float64 fields x, y and z; it lacks "
                        f"{', '.join(missing)} (fields: {', '.join(fields) or 'none'})")
    order = ">" if msg.is_bigendian else "<"
    dtype = np.dtype({"names": list("xyz"), "formats": [order + POINTFIELD_TYPES[int(fields[k].datatype)] for k in "xyz"],
                      "offsets": [int(fields[k].offset) for k in "xyz"], "itemsize": int(msg.point_step)})
    data = bytes(msg.data)
    if len(data) < n * int(msg.point_step):
        raise GoalError(f"the goal cloud (PointCloud2) holds {len(data)} bytes for {n} points of {msg.point_step}")
    rec = np.frombuffer(data[:n * int(msg.point_step)], dtype=dtype, count=n)
    return np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
