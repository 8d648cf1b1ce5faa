"""The six benchmark tasks (after DexDeform), rebuilt for LEAP hands, with the scripted demonstrations
whose final states are the goals.

Each task gives a scene (dough shape, material, hands and where they start) and five demonstrations:
keyframed action sequences written here (`Script`), run in our own simulator, so every goal is physically
reachable by our hand. Deviations from DexDeform are listed in DEVIATIONS and in the task docstrings.

Coordinates are the unit-cube domain with y up; the floor is at `floor` (the profile's wall thickness).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from ..hand import JOINT_NAMES, NUM_JOINTS
from . import shapes
from .hand_rig import HandPlacement, axis_angle_to_matrix
from .simulator import Scene

HORIZON = 150  # env steps: 15 skills of 10 actions
HAND_SCALE = 2.0
# palm -z is where the fingers close towards; palm +x is where they point.
PALM_UP = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # fingers +z, palm faces +y
PALM_DOWN = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # fingers +z, palm faces -y
PALM_SURFACE = 0.061  # height of the palm's pads above the base point (scale 2), when the palm faces up

DEVIATIONS = [
    "All tasks: LEAP hands (16 joints + 6 base DoF, 22 actions per hand) instead of Shadow hands (26); hand "
    "scale 2.0; 13 collision primitives per hand (12 finger capsules + palm box) instead of 19.",
    "All tasks: goals are the final states of our own keyframed demonstrations in this simulator (DexDeform's "
    "are human teleoperation on a Shadow hand, which a LEAP hand cannot replay).",
    "All tasks: horizon 150 env steps (15 skills x 10); DexDeform demos run up to 300 steps.",
    "Quick profile: 48^3 grid, particles per object 2000 instead of 10000, and substeps sized by the material "
    "(CFL number 0.5 of the elastic wave): 13 per 2 ms env step for E = 4000, 41 for the stiff tasks (Bun, "
    "Dumpling, E = 40000); the paper profile keeps DexDeform's dt 5e-5 (40 substeps) for every task.",
    "Folding: the disc lies on a palm-up hand held above the floor, as in the D-Cubed real-world LEAP task "
    "(DexDeform folds a disc lying on the floor with a palm-down Shadow hand); the five goals fold it "
    "straight, after turning the hand left or right, with two fingers only, and folded then pressed by the thumb.",
    "Wrap: a sheet (0.44 x 0.02 x 0.16) lies over a ball (r 0.06) on the floor and the hand presses it down "
    "around the ball (DexDeform: a 0.7 x 0.05 x 0.1 strip beside the ball).",
    "Flip: the disc is 0.016 thick (DexDeform 0.006, below one grid cell at either profile).",
    "Bun, Dumpling: hands start palm-down at the left and right of the disc and press and pinch it; "
    "Rope: the two ropes lie along z and the hands start above their ends.",
]


# --------------------------------------------------------------------------------------------------------
# Keyframed action scripts
# --------------------------------------------------------------------------------------------------------
JOINT_GROUPS = {
    "side": [0, 4, 8], "mcp": [1, 5, 9], "pip": [2, 6, 10], "dip": [3, 7, 11], "thumb": [12, 13, 14, 15],
    "index": [1, 2, 3], "middle": [5, 6, 7], "ring": [9, 10, 11], "curl": [1, 2, 3, 5, 6, 7, 9, 10, 11],
}
BASE_AXES = {"x": 16, "y": 17, "z": 18, "rx": 19, "ry": 20, "rz": 21}


class Script:
    """Builds an action sequence (T, n_hands * per_hand) from segments of constant actions."""

    def __init__(self, n_hands: int, fixed_base: bool):
        self.n_hands, self.per_hand = n_hands, NUM_JOINTS + (0 if fixed_base else 6)
        self.segments: list[np.ndarray] = []

    def _index(self, name: str) -> list[int]:
        if name in JOINT_GROUPS:
            return JOINT_GROUPS[name]
        if name in JOINT_NAMES:
            return [JOINT_NAMES.index(name)]
        if name in BASE_AXES and self.per_hand > NUM_JOINTS:
            return [BASE_AXES[name]]
        raise KeyError(f"unknown action name {name!r} (joints, groups {list(JOINT_GROUPS)} or base {list(BASE_AXES)})")

    def add(self, steps: int, *hands: dict):
        """`steps` env steps; one dict per hand of {action name: value in [-1, 1]} (missing hands hold still)."""
        seg = np.zeros((steps, self.n_hands * self.per_hand))
        for h, actions in enumerate(hands):
            for name, value in actions.items():
                for i in self._index(name):
                    seg[:, h * self.per_hand + i] = value
        self.segments.append(seg)
        return self

    def build(self, horizon: int = HORIZON) -> np.ndarray:
        a = np.concatenate(self.segments) if self.segments else np.zeros((0, self.n_hands * self.per_hand))
        if len(a) > horizon:
            raise ValueError(f"script is {len(a)} steps, longer than the horizon {horizon}")
        return np.concatenate([a, np.zeros((horizon - len(a), a.shape[1]))])


# --------------------------------------------------------------------------------------------------------
# Tasks
# --------------------------------------------------------------------------------------------------------
@dataclass
class TaskSpec:
    name: str
    description: str
    n_hands: int
    fixed_base: bool
    make_scene: Callable[[float, int], Scene]  # (floor height, particles per 10k-object) -> Scene
    demos: list[Callable[[], np.ndarray]] = field(default_factory=list)
    horizon: int = HORIZON

    def script(self) -> Script:
        return Script(self.n_hands, self.fixed_base)


def _yaw(angle: float) -> np.ndarray:
    return axis_angle_to_matrix(np.array([0.0, angle, 0.0]))


# ---- Folding ------------------------------------------------------------------------------------------
def folding_scene(floor: float, n: int) -> Scene:
    base = np.array([0.456, 0.14, 0.35])
    disc = shapes.cylinder(n, (0.5, base[1] + PALM_SURFACE + 0.012, 0.37), 0.16, 0.01, seed=0)
    return Scene(disc, 4000.0, 0.2, 250.0, (0.0, -10.0, 0.0), [HandPlacement("right", tuple(base), PALM_UP)],
                 HAND_SCALE, 0.9, False, "folding")


def _fold(s: Script, steps: int = 70, fingers: str = "curl", pip: float = 0.5) -> Script:
    mcp = {"curl": "mcp", "two": None}[fingers]
    if mcp:
        return s.add(steps, {"mcp": 1.0, "pip": pip})
    return s.add(steps, {"index_mcp_forward": 1.0, "middle_mcp_forward": 1.0, "index_pip": pip, "middle_pip": pip})


def _folding_demos(spec: TaskSpec):
    return [
        lambda: _fold(spec.script().add(10, {}), 80).build(),
        lambda: _fold(spec.script().add(10, {}).add(45, {"ry": 1.0}), 75).build(),
        lambda: _fold(spec.script().add(10, {}).add(45, {"ry": -1.0}), 75).build(),
        lambda: _fold(spec.script().add(10, {}), 85, fingers="two").build(),
        lambda: _fold(spec.script().add(10, {}), 70).add(50, {"thumb": 1.0, "thumb_mcp": 0.5}).build(),
    ]


# ---- Wrap ---------------------------------------------------------------------------------------------
def wrap_scene(floor: float, n: int) -> Scene:
    ball_r = 0.06
    ball = shapes.sphere(n // 3, (0.5, floor + ball_r, 0.5), ball_r, seed=1)
    sheet = shapes.box(n, (0.5, floor + 2 * ball_r + 0.012, 0.5), (0.44, 0.02, 0.16), seed=2)
    base = np.array([0.5, floor + 0.3, 0.26])
    return Scene(np.concatenate([sheet, ball]), 4000.0, 0.2, 200.0, (0.0, -5.0, 0.0),
                 [HandPlacement("right", tuple(base), PALM_DOWN)], HAND_SCALE, 0.9, False, "wrap")


def _wrap_demos(spec: TaskSpec):
    # the palm-down hand starts above the sheet's near edge; x moves it along the sheet
    def press(s, side_steps, down=14, hold=6):
        s.add(abs(side_steps), {"x": np.sign(side_steps)} if side_steps else {})
        return s.add(down, {"y": -1.0}).add(hold, {"curl": 0.6}).add(down, {"y": 1.0})

    return [
        lambda: press(press(spec.script().add(10, {}), -16), 32).build(),  # both ends: left, then right
        lambda: press(spec.script().add(10, {}), -16, down=16, hold=20).build(),
        lambda: press(spec.script().add(10, {}), 16, down=16, hold=20).build(),
        lambda: spec.script().add(10, {}).add(14, {"y": -1.0}).add(30, {"curl": 1.0}).add(20, {"z": 1.0}).build(),
        lambda: press(press(spec.script().add(10, {}), 16), -32).add(20, {"z": 1.0, "y": -0.3}).build(),
    ]


# ---- Flip ---------------------------------------------------------------------------------------------
def flip_scene(floor: float, n: int) -> Scene:
    base = np.array([0.456, 0.30, 0.30])
    disc = shapes.cylinder(n, (0.5, base[1] + PALM_SURFACE + 0.01, 0.36), 0.1, 0.008, seed=3)
    return Scene(disc, 4000.0, 0.2, 130.0, (0.0, -3.0, 0.0), [HandPlacement("right", tuple(base), PALM_UP)],
                 HAND_SCALE, 0.5, True, "flip")


def _flip_demos(spec: TaskSpec):
    # the fingers lift the disc's far edge slowly enough that it turns over rather than flies off
    return [
        lambda: spec.script().add(5, {}).add(100, {"mcp": 0.4, "pip": 0.3}).build(),
        lambda: spec.script().add(5, {}).add(100, {"mcp": 0.5, "pip": 0.5}).add(40, {"mcp": -0.5}).build(),
        lambda: spec.script().add(5, {}).add(110, {"index": 0.4, "middle": 0.4}).build(),
        lambda: spec.script().add(5, {}).add(80, {"mcp": 0.5}).add(60, {"thumb": 0.6}).build(),
        lambda: spec.script().add(5, {}).add(100, {"mcp": 0.35, "pip": 0.35, "dip": 0.35}).add(40, {"side": 0.6}).build(),
    ]


# ---- two-hand tasks -----------------------------------------------------------------------------------
def _two_hands(floor: float, height: float, gap: float, z: float) -> list[HandPlacement]:
    """Palm-down hands left and right of the centre, fingers pointing at each other (along x)."""
    # right hand fingers -> -x (towards the centre), left hand fingers -> +x; both palms face down
    right_R = _yaw(-np.pi / 2) @ PALM_DOWN
    left_R = _yaw(np.pi / 2) @ PALM_DOWN
    return [HandPlacement("right", (0.5 + gap, floor + height, z), right_R),
            HandPlacement("left", (0.5 - gap, floor + height, z), left_R)]


def bun_scene(floor: float, n: int) -> Scene:
    disc = shapes.cylinder(n, (0.5, floor + 0.02, 0.5), 0.16, 0.02, seed=4)
    return Scene(disc, 40000.0, 0.2, 100.0, (0.0, -10.0, 0.0), _two_hands(floor, 0.10, 0.34, 0.55),
                 HAND_SCALE, 0.9, False, "bun")


def dumpling_scene(floor: float, n: int) -> Scene:
    disc = shapes.cylinder(n, (0.5, floor + 0.012, 0.5), 0.16, 0.012, seed=5)
    return Scene(disc, 40000.0, 0.2, 250.0, (0.0, -10.0, 0.0), _two_hands(floor, 0.10, 0.34, 0.55),
                 HAND_SCALE, 0.9, False, "dumpling")


def _squeeze(spec: TaskSpec, inward: int, down: int, curl: float, lift: int = 0, twist: float = 0.0):
    """Both hands descend, move towards the centre (world -x for the right hand, +x for the left), curl,
    and optionally lift with a twist."""
    s = spec.script().add(8, {})
    s.add(down, {"y": -1.0}, {"y": -1.0})
    s.add(inward, {"x": -1.0}, {"x": 1.0})
    s.add(30, {"curl": curl, "thumb": curl}, {"curl": curl, "thumb": curl})
    if lift:
        s.add(lift, {"y": 1.0, "rz": twist}, {"y": 1.0, "rz": -twist})
    return s.build()


def _bun_demos(spec: TaskSpec):
    return [lambda: _squeeze(spec, 14, 6, 1.0), lambda: _squeeze(spec, 18, 6, 1.0, lift=10),
            lambda: _squeeze(spec, 12, 8, 0.6), lambda: _squeeze(spec, 20, 5, 1.0, lift=20),
            lambda: _squeeze(spec, 16, 7, 1.0, lift=10, twist=1.0)]


def _dumpling_demos(spec: TaskSpec):
    return [lambda: _squeeze(spec, 16, 8, 0.8), lambda: _squeeze(spec, 20, 8, 1.0),
            lambda: _squeeze(spec, 12, 8, 1.0, lift=8), lambda: _squeeze(spec, 22, 7, 0.5, lift=15),
            lambda: _squeeze(spec, 18, 8, 1.0, lift=12, twist=0.8)]


def rope_scene(floor: float, n: int) -> Scene:
    ropes = [shapes.box(n, (0.42, floor + 0.025, 0.5), (0.05, 0.05, 0.6), seed=6),
             shapes.box(n, (0.58, floor + 0.025, 0.5), (0.05, 0.05, 0.6), seed=7)]
    # palm-down hands above the ropes' near ends, fingers along +z
    hands = [HandPlacement("right", (0.62, floor + 0.12, 0.12), PALM_DOWN),
             HandPlacement("left", (0.38, floor + 0.12, 0.12), PALM_DOWN)]
    return Scene(np.concatenate(ropes), 4000.0, 0.2, 250.0, (0.0, -10.0, 0.0), hands, HAND_SCALE, 0.9, False, "rope")


def _rope_demos(spec: TaskSpec):
    def bend(sweep_r: float, sweep_l: float, steps: int = 30, press: int = 6, forward: int = 0):
        s = spec.script().add(6, {})
        if forward:
            s.add(forward, {"z": 1.0}, {"z": 1.0})
        s.add(press, {"y": -1.0}, {"y": -1.0})
        s.add(steps, {"x": sweep_r}, {"x": sweep_l})
        return s.add(press, {"y": 1.0}, {"y": 1.0}).build()

    return [lambda: bend(-1.0, 1.0), lambda: bend(1.0, -1.0), lambda: bend(-1.0, -1.0, 25),
            lambda: bend(-1.0, 1.0, 20, forward=20), lambda: bend(1.0, 1.0, 25, forward=10)]


def _register() -> dict[str, TaskSpec]:
    specs = [
        TaskSpec("folding", "fold a disc of dough lying on a palm-up hand", 1, False, folding_scene),
        TaskSpec("wrap", "wrap a dough sheet around a ball", 1, False, wrap_scene),
        TaskSpec("flip", "flip a thin disc on a fixed, palm-up hand", 1, True, flip_scene),
        TaskSpec("bun", "pinch a stiff disc into a bun with two hands", 2, False, bun_scene),
        TaskSpec("rope", "bend two ropes with two hands", 2, False, rope_scene),
        TaskSpec("dumpling", "squeeze a stiff disc into a dumpling with two hands", 2, False, dumpling_scene),
    ]
    demo_makers = {"folding": _folding_demos, "wrap": _wrap_demos, "flip": _flip_demos, "bun": _bun_demos,
                   "rope": _rope_demos, "dumpling": _dumpling_demos}
    for spec in specs:
        spec.demos = demo_makers[spec.name](spec)
    return {s.name: s for s in specs}


TASKS: dict[str, TaskSpec] = _register()


BASES = ("free", "fixed")  # free: the task's own action space; fixed: the wrist held where the task puts it


def get_task(name: str, base: str = "free") -> TaskSpec:
    """The task `name`; with base "fixed", a single-hand task in the fixed-base action space (16 joint
    actions, the wrist held where the task places it, as Flip's): a real LEAP hand has no arm, so such a plan
    is exactly what the hand executes. The goals stay the task's own."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; the tasks are {', '.join(TASKS)}")
    if base not in BASES:
        raise ValueError(f"unknown base {base!r}; one of {', '.join(BASES)}")
    spec = TASKS[name]
    if base == "free" or spec.fixed_base:
        return spec
    if spec.n_hands != 1:
        raise ValueError(f"task {name!r} has {spec.n_hands} hands: base fixed plans single-hand tasks only")
    make = spec.make_scene
    return replace(spec, fixed_base=True, make_scene=lambda floor, n: replace(make(floor, n), fixed_base=True),
                   demos=[])


def build_scene(spec: TaskSpec, profile: str, sim_overrides: dict | None = None) -> Scene:
    """The task's scene in the profile's grid and particle count (sim_overrides: some of them changed, as the
    screening simulator's are)."""
    from .. import config

    cfg = config.deep_update(config.profile(profile)["sim"], sim_overrides or {})
    floor = cfg["bound"] / cfg["n_grid"]
    return spec.make_scene(floor, int(cfg["particles"]))


def screening_settings(profile: str) -> dict:
    """The profile's screening simulator (profiles.yaml `screen_sim`): the sim settings it changes."""
    from .. import config

    settings = config.profile(profile).get("screen_sim")
    if not settings:
        raise ValueError(f"profile {profile!r} has no screening simulator (profiles.yaml screen_sim)")
    return dict(settings)


def make_simulator(name: str, profile: str = "quick", n_envs: int = 1, arch: str | None = None, base: str = "free",
                   screen: bool = False):
    """A simulator of task `name` in the given profile, with B = n_envs environments (base: get_task); `screen`:
    the profile's coarser screening simulator of it (screen_sim), a fraction of a rollout's compute."""
    from .simulator import Simulator

    spec = get_task(name, base)
    overrides = screening_settings(profile) if screen else None
    return Simulator(build_scene(spec, profile, overrides), n_envs=n_envs, profile=profile, arch=arch,
                     sim_overrides=overrides)
