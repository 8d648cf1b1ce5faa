"""The play dataset: task-agnostic LEAP hand motion as per-step actions, and its synthetic generator.

The paper records 20 minutes (~50K steps) of a person's hand retargeted to the robot hand: opening and
closing the hand, moving single fingers, pinching, moving and flexing the wrist through the workspace.
`generate()` makes the same kinds of motion for the LEAP hand:

* the fingers follow a sequence of target poses (open/close the whole hand, one finger at a time,
  thumb-finger pinches, spreading, free poses), each reached by a minimum-jerk submovement whose duration
  follows from its distance (human point-to-point timing: bell-shaped speed profile, peak speed well
  under the action limit), sometimes starting before the previous one ends (overlapping submovements),
  with pauses between;
* the wrist (the hand's base) independently moves and turns between targets in a box around where the
  episode started, or rests;
* optionally (`brisk_fraction`, off in the shipped data) a share of brisk episodes (`BRISK`): fingers and
  wrist at up to the action limit, often in steady constant-velocity pushes, the wrist through a box twice
  as wide; or of reaching episodes (`REACH`, `brisk_style: reach`): that wrist with calm fingers; or of
  command episodes (`COMMAND`, `brisk_style: command`): controls held at steady values, as with a gamepad.
  All three measured and not shipped: they plan worse or no better (docs/skills.md).

Everything is stored as actions in the contract of DESIGN.md: per step 22 numbers in [-1, 1], 16 joint
deltas in units of `joint_delta_rad` and 6 base deltas in units of `base_translation` and
`base_rotation_rad` (world frame, about the wrist). Joint trajectories are recovered by integrating the
deltas from each episode's start pose with clipping to the joint limits, exactly as the simulator's
hand rig does (`integrate_joints`).

The format (`PlayData`) is episodes laid end to end: `actions` (N, 22), `starts` (E + 1) offsets (CSR),
`q0` (E, 16) start poses. The MCAP importer (`mcap_import.py`) writes the same format.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path

import numpy as np

from ..config import profile as sim_profile
from ..hand import LOWER, NUM_JOINTS, UPPER
from ..hand.rotations import axis_angle_to_matrix, matrix_to_axis_angle

ACTION_DIM = NUM_JOINTS + 6
FINGER_JOINTS = {"index": [0, 1, 2, 3], "middle": [4, 5, 6, 7], "ring": [8, 9, 10, 11], "thumb": [12, 13, 14, 15]}
SIDE = [0, 4, 8]          # MCP side (abduction) of index, middle, ring
FORWARD = [1, 5, 9]       # MCP forward (flexion)
PIP = [2, 6, 10]
DIP = [3, 7, 11]

# Named poses in sim radians (0 = open flat hand; positive closes).
OPEN = np.zeros(NUM_JOINTS)
FIST = np.array([0.0, 1.75, 1.45, 1.05,  0.0, 1.8, 1.45, 1.05,  0.0, 1.8, 1.45, 1.05,  1.3, 0.5, 0.9, 0.9])
RELAXED = np.array([0.0, 0.35, 0.3, 0.2,  0.0, 0.4, 0.3, 0.2,  0.0, 0.45, 0.35, 0.25,  0.4, 0.3, 0.2, 0.2])
# Thumb-tip-to-fingertip pinches (index, middle, ring): found by minimising the distance between the two
# tip points with the batched FK (Adam, 200 steps from the open hand with the thumb at cmc = axl = 1, a small
# pull towards the open hand); the tip points end ~2 mm apart, i.e. the pads touch. See `pinch_gap`.
PINCH = {
    "index": np.array([-0.85, 0.80, 0.83, 0.76,  0, 0, 0, 0,  0, 0, 0, 0,  0.77, 0.55, 0.66, 0.41]),
    "middle": np.array([0, 0, 0, 0,  -0.77, 0.86, 0.74, 0.65,  0, 0, 0, 0,  1.10, 0.61, 0.74, 0.53]),
    "ring": np.array([0, 0, 0, 0,  0, 0, 0, 0,  -0.86, 0.91, 0.70, 0.57,  1.54, 0.66, 0.71, 0.53]),
}
# Postural synergies (rows, sim radians at weight 1): how a human hand's joints move together.
SYNERGIES = np.array([
    FIST - OPEN,                                                                      # close the hand
    [0, 0.3, 0.3, 0.2, 0, 0.2, 0.2, 0.1, 0, 0.1, 0.1, 0.1, 1.4, 0.9, 0.6, 0.5],          # thumb opposition
    [0.7, 0, 0, 0, 0.1, 0, 0, 0, -0.7, 0, 0, 0, 0.3, 0, 0, 0],                         # spread the fingers
    [0, 1.2, 0.8, 0.6, 0, -0.6, -0.4, -0.3, 0, -0.6, -0.4, -0.3, 0, 0, 0, 0],          # index against the rest
])
MARGIN = 0.03  # rad kept from every joint limit by the generator's targets
MOTIONS = {  # finger motion kinds and how often each is chosen
    "open_close": 0.24, "single_finger": 0.24, "pinch": 0.2, "spread": 0.1, "free": 0.22,
}


# ---------------------------------------------------------------------------------------------- dataset
@dataclass
class PlayData:
    """Episodes of single-hand actions laid end to end (see the module docstring)."""
    actions: np.ndarray                  # (N, 22) float32 in [-1, 1]
    starts: np.ndarray                   # (E + 1,) int64; episode e is actions[starts[e]:starts[e + 1]]
    q0: np.ndarray                       # (E, 16) float64 joint angles at each episode's start
    info: dict = field(default_factory=dict)  # provenance: source, seed, step scales, ...

    def __post_init__(self):
        self.actions = np.asarray(self.actions, dtype=np.float32)
        self.starts = np.asarray(self.starts, dtype=np.int64)
        self.q0 = np.asarray(self.q0, dtype=np.float64).reshape(-1, NUM_JOINTS)
        if self.actions.ndim != 2 or self.actions.shape[1] != ACTION_DIM:
            raise ValueError(f"play data: actions must be (N, {ACTION_DIM}), got {self.actions.shape}")
        if (self.starts[0] != 0 or self.starts[-1] != len(self.actions) or np.any(np.diff(self.starts) <= 0)
                or len(self.q0) != len(self.starts) - 1):
            raise ValueError("play data: episode offsets do not match the actions and start poses")

    @property
    def n_steps(self) -> int:
        return len(self.actions)

    @property
    def n_episodes(self) -> int:
        return len(self.starts) - 1

    def episode(self, e: int) -> np.ndarray:
        return self.actions[self.starts[e]:self.starts[e + 1]]

    def joint_delta(self) -> float:
        return float(self.info.get("joint_delta_rad", sim_profile("quick")["action"]["joint_delta_rad"]))

    def joints(self, e: int) -> np.ndarray:
        """Joint angles (T + 1, 16) of episode e: its start pose, then after each step."""
        return integrate_joints(self.episode(e)[:, :NUM_JOINTS], self.q0[e], self.joint_delta())

    def window_starts(self, length: int, stride: int = 1) -> np.ndarray:
        """Global indices i such that actions[i:i + length] lies inside one episode."""
        out = [np.arange(s, e - length + 1, stride) for s, e in zip(self.starts[:-1], self.starts[1:])
               if e - s >= length]
        return np.concatenate(out) if out else np.zeros(0, np.int64)

    def windows(self, length: int, stride: int = 1) -> np.ndarray:
        """All windows (M, length, 22) of consecutive actions that stay inside an episode."""
        idx = self.window_starts(length, stride)
        return self.actions[idx[:, None] + np.arange(length)]

    def split(self, holdout_fraction: float) -> tuple["PlayData", "PlayData"]:
        """(train, held out): the last ceil(fraction * E) episodes are held out (at least one of each)."""
        E = self.n_episodes
        if E < 2:
            raise ValueError("play data: need at least 2 episodes to hold some out")
        n_hold = min(E - 1, max(1, int(np.ceil(holdout_fraction * E))))
        return self.subset(range(E - n_hold)), self.subset(range(E - n_hold, E))

    def subset(self, episodes) -> "PlayData":
        episodes = list(episodes)
        acts = [self.episode(e) for e in episodes]
        starts = np.concatenate([[0], np.cumsum([len(a) for a in acts])])
        return PlayData(np.concatenate(acts), starts, self.q0[episodes], dict(self.info))

    def hash(self) -> str:
        """sha256 over the arrays (not the provenance): equal data, equal hash."""
        h = hashlib.sha256()
        for a in (self.actions, self.starts, self.q0):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()

    def save(self, path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, actions=self.actions, starts=self.starts, q0=self.q0,
                            info=np.array(json.dumps(self.info)))
        return path

    @classmethod
    def load(cls, path) -> "PlayData":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"play data file {path} does not exist")
        try:
            with np.load(path, allow_pickle=False) as f:
                return cls(f["actions"], f["starts"], f["q0"], json.loads(str(f["info"])))
        except (OSError, KeyError, ValueError) as e:
            raise ValueError(f"play data file {path} is not a dcubed play dataset (.npz): {e}") from e

    @classmethod
    def concatenate(cls, parts: list["PlayData"]) -> "PlayData":
        acts = np.concatenate([p.actions for p in parts])
        starts = np.concatenate([[0]] + [p.starts[1:] + off for p, off in
                                         zip(parts, np.cumsum([0] + [p.n_steps for p in parts[:-1]]))])
        info = dict(parts[0].info)
        info["parts"] = [p.info.get("source", "?") for p in parts]
        return cls(acts, starts, np.concatenate([p.q0 for p in parts]), info)


def integrate_joints(joint_actions: np.ndarray, q0: np.ndarray, joint_delta: float) -> np.ndarray:
    """(..., T, 16) joint actions from q0 (..., 16) -> joint angles (..., T + 1, 16), clipped per step
    to the joint limits as the hand rig does."""
    joint_actions = np.clip(np.asarray(joint_actions, dtype=np.float64), -1.0, 1.0)
    q = np.broadcast_to(np.asarray(q0, dtype=np.float64), joint_actions.shape[:-2] + (NUM_JOINTS,)).copy()
    out = [q]
    for t in range(joint_actions.shape[-2]):
        q = np.clip(q + joint_delta * joint_actions[..., t, :], LOWER, UPPER)
        out.append(q)
    return np.stack(out, -2)


def track_joints(q_target: np.ndarray, joint_delta: float) -> tuple[np.ndarray, np.ndarray]:
    """Actions (T - 1, 16) that make the rig follow q_target (T, 16) as closely as the unit action bound
    allows: each step heads for the next target from where the rig actually is (no drift). Returns the
    actions and the rig's joint angles (T, 16)."""
    q_target = np.clip(np.asarray(q_target, dtype=np.float64), LOWER, UPPER)
    q = q_target[0].copy()
    acts, qs = [], [q.copy()]
    for t in range(1, len(q_target)):
        a = np.clip((q_target[t] - q) / joint_delta, -1.0, 1.0)
        q = np.clip(q + joint_delta * a, LOWER, UPPER)
        acts.append(a)
        qs.append(q.copy())
    return np.array(acts).reshape(-1, NUM_JOINTS), np.array(qs)


def pinch_gap(finger: str) -> float:
    """Distance (m) between the thumb's and `finger`'s fingertip points in the stored pinch pose."""
    from ..hand import fingertip_positions

    tips = fingertip_positions(PINCH[finger])
    return float(np.linalg.norm(tips[("index", "middle", "ring").index(finger)] - tips[3]))


# ---------------------------------------------------------------------------------------------- generator
def _min_jerk(tau: np.ndarray) -> np.ndarray:
    tau = np.clip(tau, 0.0, 1.0)
    return tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)


PEAK = 1.875  # peak speed of a minimum-jerk move = PEAK * distance / duration


def _steady(tau: np.ndarray, ramp: float) -> np.ndarray:
    """Position profile of a steady move: speed ramps up linearly over `ramp` of the move, holds, ramps
    down (a push at constant velocity); peak speed = distance / duration / (1 - ramp)."""
    tau = np.clip(tau, 0.0, 1.0)
    up, down = tau ** 2 / (2 * ramp), (1 - ramp) - (1 - tau) ** 2 / (2 * ramp)
    return np.where(tau < ramp, up, np.where(tau > 1 - ramp, down, tau - ramp / 2)) / (1 - ramp)


STEADY_RAMP = 0.15  # share of a steady move spent speeding up (and as much slowing down)


def _superpose(n_steps: int, start: np.ndarray, moves: list) -> np.ndarray:
    """Sum of submovements: moves = [(t0, duration, displacement, steady)] -> (n_steps, D); a move is
    minimum-jerk, or a steady push when `steady`."""
    out = np.broadcast_to(start, (n_steps, len(start))).copy()
    t = np.arange(n_steps, dtype=np.float64)
    for t0, dur, disp, steady in moves:
        tau = (t - t0) / dur
        out += (_steady(tau, STEADY_RAMP) if steady else _min_jerk(tau))[:, None] * disp[None]
    return out


def _plan(rng, n_steps, start, choose_target, speed, min_dur, hold, overlap, scale=None, steady=0.0):
    """Submovements from target to target until n_steps are covered.

    speed: peak speed per step (per coordinate, in the coordinate's own units, after `scale`), or a
    (low, high) range each move draws its own from; a move takes at least peak factor * max|displacement /
    scale| / speed steps, stretched by a random factor. steady: the share of moves that are steady pushes
    (constant velocity between short ramps) instead of minimum-jerk.
    """
    scale = np.ones(len(start)) if scale is None else scale
    moves, t, current = [], 0.0, np.array(start, float)
    while t < n_steps:
        target = choose_target(rng, current)
        disp = target - current
        v = rng.uniform(*speed) if isinstance(speed, tuple) else speed
        is_steady = steady > 0 and rng.random() < steady
        peak = 1.0 / (1.0 - STEADY_RAMP) if is_steady else PEAK
        need = peak * np.max(np.abs(disp) / scale) / v
        dur = max(min_dur, need) * (1.0 if is_steady else rng.uniform(1.0, 1.8))
        moves.append((t, dur, disp, is_steady))
        current = target
        if rng.random() < overlap and not is_steady:   # the next move starts before this one ends
            t += dur * rng.uniform(0.7, 0.95)
        else:
            t += dur + (rng.integers(hold[0], hold[1]) if rng.random() < 0.6 else 0)
    return _superpose(n_steps, np.asarray(start, float), moves)


def _finger_target(rng, q: np.ndarray) -> np.ndarray:
    kind = rng.choice(list(MOTIONS), p=np.array(list(MOTIONS.values())) / sum(MOTIONS.values()))
    lo, hi = LOWER + MARGIN, UPPER - MARGIN
    if kind == "open_close":
        # whole-hand synergy; alternate between mostly open and mostly closed
        closed = float(np.mean(q[FORWARD])) / FIST[1]
        c = rng.uniform(0.0, 0.3) if closed > 0.5 else rng.uniform(0.55, 1.0)
        target = (1 - c) * (OPEN + rng.uniform(-0.15, 0.05) * np.isin(np.arange(16), FORWARD)) + c * FIST
        target = target + rng.normal(0, 0.03, NUM_JOINTS)
        target[SIDE] = rng.normal(0, 0.12, 3) * (1 - c)
    elif kind == "single_finger":
        finger = rng.choice(list(FINGER_JOINTS))
        target = q.copy()
        j = FINGER_JOINTS[finger]
        if finger == "thumb":
            target[j] = rng.uniform(lo[j], np.minimum(hi[j], [1.9, 1.6, 1.5, 1.5]))
        else:
            flex = rng.uniform(-0.1, 1.0)
            target[j[1]] = flex * FIST[1] + rng.normal(0, 0.08)
            target[j[2]] = max(flex, 0.0) * rng.uniform(0.6, 1.0) * FIST[2]
            target[j[3]] = 0.75 * target[j[2]] + rng.normal(0, 0.05)      # DIP follows PIP, as in a human hand
            target[j[0]] = rng.normal(0, 0.15) * (1 - abs(flex))
    elif kind == "pinch":
        finger = rng.choice(list(PINCH))
        depth = rng.uniform(0.75, 1.0)
        rest = RELAXED * rng.uniform(0.0, 1.0)
        target = (1 - depth) * rest + depth * PINCH[finger] + rng.normal(0, 0.04, NUM_JOINTS)
        others = [f for f in ("index", "middle", "ring") if f != finger]
        for f in others:                    # the fingers not pinching stay relaxed or curl
            j = FINGER_JOINTS[f]
            target[j] = RELAXED[j] * rng.uniform(0.0, 2.5)
    elif kind == "spread":
        target = q.copy()
        s = rng.uniform(0.2, 0.8)
        target[SIDE] = np.array([s, 0.0, -s]) * rng.uniform(0.7, 1.0) + rng.normal(0, 0.05, 3)
        if rng.random() < 0.5:
            target[SIDE] *= -0.4            # press the fingers together instead
        target[FORWARD] = np.minimum(target[FORWARD], 0.4)
    else:  # free: a pose mixed from postural synergies (closing, thumb opposition, spread, index vs others)
        c = rng.uniform([0.0, 0.0, -0.6, -0.5], [1.0, 1.0, 0.8, 0.5])
        target = RELAXED * 0.5 + SYNERGIES.T @ c + rng.normal(0, 0.03, NUM_JOINTS)
    return np.clip(target, lo, hi)


def _wrist_target_fn(style: PlayStyle):
    def choose(rng, x):
        if rng.random() < style.rest:       # rest where it is
            return x.copy()
        target = x.copy()
        if rng.random() < 0.7:
            target[:3] = rng.uniform(-style.box, style.box, 3)
        if rng.random() < 0.7:              # flex/extend, deviate, roll
            target[3:] = rng.uniform(-style.turn, style.turn, 3) * np.array([1.0, 0.6, 1.0])
        return target
    return choose


@dataclass(frozen=True)
class PlayStyle:
    """How an episode moves. Fingers: peak speed (a fraction of the action limit, or a range each move draws
    from) and the share of steady pushes. Wrist: targets in a box of +-box (sim units) and +-turn (rad) around
    the episode's start, its peak speed and share of steady pushes, how often it rests, and its shortest move
    and pause range (steps)."""
    finger_speed: float | tuple = 0.8
    finger_steady: float = 0.0
    box: float = 0.12
    turn: float = 0.5
    speed: float | tuple = 0.5
    steady: float = 0.0
    rest: float = 0.35
    min_dur: int = 15
    hold: tuple = (10, 60)


CALM = PlayStyle()
# Brisk play: the wrist sweeps the whole reachable workspace and the fingers close and open at up to the
# action limit, often in steady pushes (towards and away from a surface, across it; a whole-hand squeeze)
# with short pauses -- what a person does when they knead or grab something rather than wave a hand in place.
BRISK = PlayStyle(finger_speed=(0.5, 1.0), finger_steady=0.5, box=0.25, turn=0.8, speed=(0.3, 1.0), steady=0.5,
                  rest=0.25, min_dur=6, hold=(3, 30))
# Reaching play: BRISK's wrist (the whole workspace at up to the action limit) with CALM's fingers -- what the
# two-hand tasks' approach needs, without the fast finger moves that toss Flip's disc (docs/skills.md).
REACH = replace(BRISK, finger_speed=CALM.finger_speed, finger_steady=CALM.finger_steady)
# Command play (`brisk_style: command`): a person driving the hand with a gamepad instead of reaching for
# targets -- each control held at a steady value, often the full action limit, for a few to forty steps, then
# released or switched: whole-hand closing and opening, one finger, the thumb, the wrist along or about one or
# two axes, with holds. Commands that would push a joint past its limit or the wrist out of its box stop there.
COMMAND_GROUPS = {"hand": FORWARD + PIP + DIP + FINGER_JOINTS["thumb"], "fingers": FORWARD + PIP + DIP,
                  "forward": FORWARD, "pip": PIP + DIP, "side": SIDE,
                  "thumb": FINGER_JOINTS["thumb"], "index": FINGER_JOINTS["index"][1:],
                  "middle": FINGER_JOINTS["middle"][1:], "ring": FINGER_JOINTS["ring"][1:]}
COMMAND = {"duration": (4, 41), "hold": 0.25, "fingers": 0.55, "wrist": 0.6, "full": 0.5, "box": 0.25, "turn": 0.8}


def _start_pose(rng) -> np.ndarray:
    """An episode's start pose: around the relaxed hand, inside the generator's margins (every style)."""
    return np.clip(RELAXED * rng.uniform(0.0, 1.5) + rng.normal(0, 0.05, NUM_JOINTS), LOWER + MARGIN, UPPER - MARGIN)


def _command_level(rng) -> float:
    """A held command's value: the full action limit half the time, else a partial press, either sign."""
    v = 1.0 if rng.random() < COMMAND["full"] else rng.uniform(0.3, 1.0)
    return v if rng.random() < 0.5 else -v


def generate_command_episode(rng, n_steps: int, joint_delta: float, base_translation: float,
                             base_rotation: float):
    """One episode of command play (COMMAND): (actions (n_steps, 22) in [-1, 1], start pose (16,))."""
    lo, hi = LOWER + MARGIN, UPPER - MARGIN
    q_start = q = _start_pose(rng)
    box = np.array([COMMAND["box"] / base_translation] * 3 + [COMMAND["turn"] / base_rotation] * 3)
    wrist = np.zeros(6)                    # where the wrist is, in action units from its start
    actions = np.zeros((n_steps, ACTION_DIM), np.float32)
    t = 0
    while t < n_steps:
        dur = int(rng.integers(*COMMAND["duration"]))
        cmd = np.zeros(ACTION_DIM)
        if rng.random() >= COMMAND["hold"]:
            if rng.random() < COMMAND["fingers"]:   # one group, sometimes two at once
                for name in rng.choice(list(COMMAND_GROUPS), size=int(rng.integers(1, 3)), replace=False):
                    cmd[COMMAND_GROUPS[name]] = _command_level(rng)
            if rng.random() < COMMAND["wrist"]:
                for axis in rng.choice(6, size=int(rng.integers(1, 3)), replace=False):
                    cmd[NUM_JOINTS + axis] = _command_level(rng)
        for k in range(t, min(t + dur, n_steps)):
            a = cmd.copy()
            q_next = np.clip(q + a[:NUM_JOINTS] * joint_delta, lo, hi)      # a joint stops at its limit
            a[:NUM_JOINTS] = (q_next - q) / joint_delta
            w_next = np.clip(wrist + a[NUM_JOINTS:], -box, box)             # the wrist stops at its box
            a[NUM_JOINTS:] = w_next - wrist
            q, wrist = q_next, w_next
            actions[k] = a
        t += dur
    return np.clip(actions, -1.0, 1.0), q_start


def generate_episode(rng, n_steps: int, joint_delta: float, base_translation: float, base_rotation: float,
                     style: PlayStyle = CALM):
    """One episode in `style`: (actions (n_steps, 22) in [-1, 1], start pose (16,))."""
    q_start = _start_pose(rng)
    speed = style.finger_speed    # peak joint speed, a fraction of the action limit (calm: 80%)
    speed = tuple(joint_delta * v for v in speed) if isinstance(speed, tuple) else joint_delta * speed
    q = _plan(rng, n_steps + 1, q_start, _finger_target, speed, min_dur=8, hold=(3, 30), overlap=0.3,
              steady=style.finger_steady)
    q = np.clip(q, LOWER, UPPER)
    joint_actions, _ = track_joints(q, joint_delta)

    # wrist: position (3) and rotation vector (3) relative to the episode's start pose
    scale = np.array([base_translation] * 3 + [base_rotation] * 3)
    x = _plan(rng, n_steps + 1, np.zeros(6), _wrist_target_fn(style), style.speed,
              min_dur=style.min_dur, hold=style.hold, overlap=0.2, scale=scale, steady=style.steady)
    trans = np.diff(x[:, :3], axis=0) / base_translation
    R = axis_angle_to_matrix(x[:, 3:])
    rot = matrix_to_axis_angle(R[1:] @ np.swapaxes(R[:-1], -1, -2)) / base_rotation   # world-frame step rotation
    actions = np.concatenate([joint_actions, trans, rot], axis=1)
    return np.clip(actions, -1.0, 1.0).astype(np.float32), q[0]


# The styles a dataset's active share (`brisk_fraction`) can move in, by name (skills.yaml data.brisk_style):
# each makes one episode, (rng, n_steps, joint_delta, base_translation, base_rotation) -> (actions, start pose).
ACTIVE_STYLES = {"brisk": partial(generate_episode, style=BRISK), "reach": partial(generate_episode, style=REACH),
                 "command": generate_command_episode}


def is_brisk(e: int, brisk_fraction: float) -> bool:
    """Whether episode e is brisk play: the share `brisk_fraction` of episodes, spread evenly through
    the dataset (so the held-out last episodes have both kinds)."""
    return int((e + 1) * brisk_fraction + 1e-9) > int(e * brisk_fraction + 1e-9)


def generate(steps: int = 50000, seed: int = 0, episode_steps: int = 1000, profile: str = "quick",
             brisk_fraction: float = 0.0, brisk_style: str = "brisk") -> PlayData:
    """Synthetic play data: ceil(steps / episode_steps) episodes, reproducible from `seed` (episode e draws
    from the generator seeded (seed, e), so a longer dataset extends a shorter one). `brisk_fraction` of
    the episodes move in the style `brisk_style` names (ACTIVE_STYLES: BRISK, REACH or COMMAND), the others as
    CALM."""
    if brisk_style not in ACTIVE_STYLES:
        raise ValueError(f"play data: unknown brisk_style {brisk_style!r} (one of {', '.join(ACTIVE_STYLES)})")
    act = sim_profile(profile)["action"]
    n_ep = max(1, int(np.ceil(steps / episode_steps)))
    lengths = [episode_steps] * (n_ep - 1) + [steps - episode_steps * (n_ep - 1)]
    acts, q0 = [], []
    for e, n in enumerate(lengths):
        make_episode = ACTIVE_STYLES[brisk_style] if is_brisk(e, brisk_fraction) else generate_episode  # CALM
        a, q = make_episode(np.random.default_rng([seed, e]), n, act["joint_delta_rad"], act["base_translation"],
                            act["base_rotation_rad"])
        acts.append(a)
        q0.append(q)
    starts = np.concatenate([[0], np.cumsum(lengths)])
    info = {"source": "synthetic", "seed": seed, "steps": steps, "episode_steps": episode_steps,
            "joint_delta_rad": act["joint_delta_rad"], "base_translation": act["base_translation"],
            "base_rotation_rad": act["base_rotation_rad"], "generator": "play_data.generate"}
    if brisk_fraction:
        info["brisk_fraction"] = brisk_fraction
        if brisk_style != "brisk":  # the datasets made before REACH existed keep their info (and hash)
            info["brisk_style"] = brisk_style
    return PlayData(np.concatenate(acts), starts, np.array(q0), info)
