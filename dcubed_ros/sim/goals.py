"""Goal shapes: the final particles of each task's five scripted demonstrations, generated in our simulator.

`generate(task, profile)` runs the five demonstrations as one batch (B = 5) and returns the goal clouds
with the actions that made them; `save`/`load` keep them in the package as compressed .npz files
(float16 coordinates, a few hundred kB per profile), `dcubed goals` regenerates them all and draws the
contact sheet. On the CPU the simulator is deterministic, so regeneration reproduces the files exactly.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .tasks import TASKS, get_task, make_simulator

GOALS_PER_TASK = 5
DATA_DIR = Path(__file__).resolve().parent.parent / "data" / "goals"


def goal_path(task: str, profile: str) -> Path:
    return DATA_DIR / profile / f"{task}.npz"


def generate(task: str, profile: str = "quick", arch: str | None = None, progress=None) -> dict:
    """Run the task's demonstrations; returns {'goals' (5, N, 3), 'actions' (5, T, A), 'initial' (N, 3)}."""
    spec = get_task(task)
    actions = np.stack([demo() for demo in spec.demos])
    sim = make_simulator(task, profile, n_envs=len(actions), arch=arch)
    try:
        initial = sim.particles()[0].copy()
        final = sim.rollout(actions, callback=progress)
        return {"goals": final, "actions": actions.astype(np.float32), "initial": initial,
                "substeps": sim.substeps, "dt": sim.dt, "n_grid": sim.n_grid}
    finally:
        sim.close()


def save(task: str, profile: str, data: dict, d0=None) -> Path:
    path = goal_path(task, profile)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"task": task, "profile": profile, "substeps": data["substeps"], "dt": data["dt"],
            "n_grid": data["n_grid"], "d0": None if d0 is None else [float(v) for v in d0]}
    np.savez_compressed(path, goals=data["goals"].astype(np.float16), actions=data["actions"],
                        meta=np.array(json.dumps(meta)))
    return path


def version(task: str, profile: str = "quick") -> str:
    """The shipped goal file's identity (the first 12 hex digits of its sha256): evaluation rows record it, so a
    figure measured on one set of goals is never taken for one on regenerated goals."""
    import hashlib

    path = goal_path(task, profile)
    if not path.is_file():
        raise FileNotFoundError(f"no goals for task {task!r} in profile {profile!r} at {path}")
    return hashlib.sha256(path.read_bytes()).hexdigest()[:12]


def load(task: str, profile: str = "quick") -> dict:
    """The shipped goals of a task: {'goals' (5, N, 3) float32, 'actions' (5, T, A), 'meta' dict}."""
    get_task(task)
    path = goal_path(task, profile)
    if not path.is_file():
        raise FileNotFoundError(f"no goals for task {task!r} in profile {profile!r} at {path}; "
                                f"make them with `dcubed goals --profile {profile} --tasks {task}`")
    try:
        with np.load(path) as f:
            return {"goals": f["goals"].astype(np.float32), "actions": f["actions"],
                    "meta": json.loads(str(f["meta"]))}
    except Exception as e:  # a truncated or foreign file
        raise ValueError(f"goal file {path} is unreadable ({e}); regenerate it with `dcubed goals`") from e


def load_goal(task: str, index: int, profile: str = "quick") -> np.ndarray:
    data = load(task, profile)
    if not 0 <= index < len(data["goals"]):
        raise IndexError(f"task {task!r} has goals 0..{len(data['goals']) - 1}, not {index}")
    return data["goals"][index]


def contact_sheet(profile: str, out: Path, tile=(240, 200), tasks=None) -> Path:
    """One image: a row per task with its initial state and its five goals."""
    import cv2

    from .render import VIEWS, Camera, render
    from .tasks import build_scene

    rows = []
    cam = Camera(*VIEWS["front"], size=tile, fov_deg=44.0)
    for name in tasks or TASKS:
        spec = get_task(name)
        data = load(name, profile)
        scene = build_scene(spec, profile)
        clouds = [scene.particles] + list(data["goals"])
        titles = [f"{name}: start"] + [f"goal {i}" for i in range(len(data["goals"]))]
        tiles = [render(c, cam, None, particle_radius=0.007, title=t) for c, t in zip(clouds, titles)]
        rows.append(np.concatenate(tiles, axis=1))
    sheet = np.concatenate(rows, axis=0)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), sheet)
    return out
