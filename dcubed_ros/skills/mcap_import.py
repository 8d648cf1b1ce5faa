"""Play data from a real hand: MCAP logs of `/leap_hand/joint_states` -> the play dataset format.

A person moves the LEAP hand (torque off, or teleoperated) while the recorder logs its joint states. The
importer reads the `sensor_msgs/msg/JointState` messages (ROS 2 profile, CDR) with the `mcap` reader and
the `mcap_ros2` decoder, orders the joints by name into motor order (`dcubed_ros.hand.JOINT_NAMES`, or the
`left_` names for a left hand), resamples the positions (sim radians, the driver's convention; pass
`convention="motor"` for motor radians) by linear interpolation onto env steps of `step_duration_s`
(default: the planner's, config/planner.yaml), and turns them into actions of the contract: joint deltas
that make the simulator's hand follow the recorded motion (`track_joints`; a faster-than-contract motion
saturates at |a| = 1 and is caught up on the next steps, never drifting), base deltas zero (the real
LEAP hand has no arm). A gap longer than `max_gap_s` between messages starts a new episode.

A file without the topic, with messages lacking joints, or a truncated/corrupt file raises `McapImportError`
naming the file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import load_yaml
from ..config import profile as sim_profile
from ..hand import LOWER, NUM_JOINTS, UPPER, joint_names
from .play_data import ACTION_DIM, PlayData, track_joints

TOPIC = "/leap_hand/joint_states"
SCHEMA = "sensor_msgs/msg/JointState"
# The ROS 2 message definition of sensor_msgs/msg/JointState with its dependencies, as ROS 2 bag writers
# store it in an MCAP schema record (ros2msg encoding).
JOINT_STATE_MSGDEF = """std_msgs/Header header
string[] name
float64[] position
float64[] velocity
float64[] effort
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""


class McapImportError(ValueError):
    """The MCAP log cannot become play data; the message names the file."""


def default_step_duration() -> float:
    try:
        return float(load_yaml("planner.yaml")["planner"]["ros__parameters"]["step_duration_s"])
    except (FileNotFoundError, KeyError, TypeError):
        return 0.05


def read_joint_states(path, topic: str = TOPIC, side: str = "right", convention: str = "sim"):
    """All joint states of `topic`: times (M,) in seconds (header stamps; the log time where a stamp is
    zero), positions (M, 16) in sim radians, motor order. Sorted by time, duplicate times dropped."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path = Path(path)
    if not path.is_file():
        raise McapImportError(f"MCAP log {path} does not exist")
    names = joint_names(side)
    times, rows, topics = [], [], set()
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for schema, channel, message, msg in reader.iter_decoded_messages():
                topics.add(channel.topic)
                if channel.topic != topic:
                    continue
                if schema is None or schema.name not in (SCHEMA, "sensor_msgs/JointState"):
                    raise McapImportError(f"{path}: topic {topic} carries {schema.name if schema else 'no schema'}, "
                                          f"not {SCHEMA}")
                index = {n: k for k, n in enumerate(msg.name)}
                missing = [n for n in names if n not in index]
                if missing:
                    raise McapImportError(f"{path}: a {topic} message (log time {message.log_time} ns) lacks "
                                          f"joints {', '.join(missing)}")
                if len(msg.position) != len(msg.name):
                    raise McapImportError(f"{path}: a {topic} message has {len(msg.name)} names but "
                                          f"{len(msg.position)} positions")
                stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
                times.append(stamp if stamp > 0 else 1e-9 * message.log_time)
                rows.append([msg.position[index[n]] for n in names])
    except McapImportError:
        raise
    except (McapError, EOFError, OSError, ValueError, KeyError, IndexError, RuntimeError) as e:
        raise McapImportError(f"{path}: the MCAP log is truncated or corrupt and cannot be read "
                              f"({type(e).__name__}: {e})") from e
    except Exception as e:  # the mcap reader raises struct.error and friends on cut-off records
        raise McapImportError(f"{path}: the MCAP log is truncated or corrupt and cannot be read "
                              f"({type(e).__name__}: {e})") from e
    if not rows:
        raise McapImportError(f"{path}: no {topic} messages (topics in the log: "
                              f"{', '.join(sorted(topics)) or 'none'})")
    t = np.asarray(times, dtype=np.float64)
    q = np.asarray(rows, dtype=np.float64)
    if convention == "motor":
        q = q - np.pi
    elif convention != "sim":
        raise ValueError(f"convention must be 'sim' or 'motor', got {convention!r}")
    order = np.argsort(t, kind="stable")
    t, q = t[order], q[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    return t[keep], q[keep]


def resample(t: np.ndarray, q: np.ndarray, step_duration_s: float, max_gap_s: float):
    """Split at gaps > max_gap_s and interpolate each piece onto a grid of step_duration_s from its first
    message: a list of (n_k, 16) joint trajectories (pieces shorter than 2 steps are dropped)."""
    cuts = np.flatnonzero(np.diff(t) > max_gap_s) + 1
    pieces = []
    for ts, qs in zip(np.split(t, cuts), np.split(q, cuts)):
        n = int(np.floor((ts[-1] - ts[0]) / step_duration_s + 1e-9)) + 1
        if n < 2:
            continue
        grid = ts[0] + step_duration_s * np.arange(n)
        pieces.append(np.stack([np.interp(grid, ts, qs[:, j]) for j in range(NUM_JOINTS)], axis=1))
    return pieces


def import_mcap(path, topic: str = TOPIC, side: str = "right", step_duration_s: float | None = None,
                max_gap_s: float = 0.5, convention: str = "sim", profile: str = "quick") -> PlayData:
    """One MCAP log -> PlayData (one episode per gap-free stretch)."""
    step = default_step_duration() if step_duration_s is None else float(step_duration_s)
    t, q = read_joint_states(path, topic, side, convention)
    pieces = resample(t, q, step, max_gap_s)
    if not pieces:
        raise McapImportError(f"{path}: the {topic} messages span less than one env step of {step} s")
    delta = sim_profile(profile)["action"]["joint_delta_rad"]
    acts, q0, saturated, clipped = [], [], 0, 0
    for qs in pieces:
        clipped += int(np.sum((qs < LOWER - 1e-9) | (qs > UPPER + 1e-9)))
        a, _ = track_joints(qs, delta)
        saturated += int(np.sum(np.abs(a) >= 1.0 - 1e-9))
        full = np.zeros((len(a), ACTION_DIM), np.float32)
        full[:, :NUM_JOINTS] = a
        acts.append(full)
        q0.append(np.clip(qs[0], LOWER, UPPER))
    starts = np.concatenate([[0], np.cumsum([len(a) for a in acts])])
    n = int(starts[-1])
    info = {"source": f"mcap:{Path(path).name}", "topic": topic, "side": side, "step_duration_s": step,
            "joint_delta_rad": delta, "messages": int(len(t)),
            "saturated_fraction": saturated / max(1, n * NUM_JOINTS),
            "clipped_samples": clipped}
    return PlayData(np.concatenate(acts), starts, np.array(q0), info)


def write_joint_state_log(path, times_s: np.ndarray, positions: np.ndarray, side: str = "right",
                          topic: str = TOPIC, frame_id: str = "", extra_topics: dict | None = None) -> Path:
    """Write an MCAP log (ROS 2 profile, CDR) of JointState messages: times (M,) s, positions (M, 16) sim
    radians. Used by the tests and to turn a recorded array into a log; `extra_topics` maps more topic
    names to (times, positions) written the same way."""
    from mcap_ros2.writer import Writer

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    names = joint_names(side)
    with open(path, "wb") as f:
        w = Writer(f)
        schema = w.register_msgdef(SCHEMA, JOINT_STATE_MSGDEF)
        for tp, (ts, qs) in {topic: (times_s, positions), **(extra_topics or {})}.items():
            for k, (ti, qi) in enumerate(zip(np.asarray(ts, float), np.asarray(qs, float))):
                sec = int(np.floor(ti))
                msg = {"header": {"stamp": {"sec": sec, "nanosec": int(round((ti - sec) * 1e9)) % 1_000_000_000},
                                  "frame_id": frame_id},
                       "name": names, "position": [float(x) for x in qi], "velocity": [], "effort": []}
                w.write_message(tp, schema, msg, log_time=int(round(ti * 1e9)), sequence=k)
        w.finish()
    return path
