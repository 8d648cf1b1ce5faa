"""What a log says about a run on the hand: the recorded trajectory, the measured joint states, and a
plot of commanded vs measured joint angles (no ROS needed: messages are decoded by mcap_ros2 from the
schemas in the file).

``log_path`` is one ``.mcap`` file or a run folder of rotated ``<stem>_<n>.mcap`` files (read in order).

Time base: the commanded trajectory starts at its ``header.stamp`` where that is set (the driver waits
for it), otherwise at the log time of the trajectory message (the driver starts on receipt); each point
is due ``time_from_start`` later. Joint states are placed at their ``header.stamp`` (the driver stamps
the bus read), or their log time where the stamp is zero. Plots use seconds from the trajectory start.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .reader import LogError, LogReader, stamp_ns

TRAJECTORY_TOPIC = "/dcubed/trajectory"
JOINT_STATES_TOPIC = "/leap_hand/joint_states"
CMD_TOPIC = "/leap_hand/cmd"


def _duration_s(d) -> float:
    return int(d.sec) + int(d.nanosec) * 1e-9


def _readers(log_path, salvage):
    from .bag import bag_files

    files = bag_files(log_path)
    if not files:
        raise LogError(log_path, "no .mcap file in this folder")
    return [LogReader(f, salvage=salvage) for f in files]


def _decoded(log_path, topic, salvage):
    for reader in _readers(log_path, salvage):
        yield from reader.decoded([topic])


def _trajectory_messages(log_path, topic, salvage):
    readers = _readers(log_path, salvage)
    return readers[0], [(m, msg) for r in readers for m, msg in r.decoded([topic])]


def recorded_trajectory(log_path, topic: str = TRAJECTORY_TOPIC, index: int = -1, salvage: bool = False):
    """The ``index``-th (default: the last) trajectory of the log: ``(joint_names, times, positions)``
    with times (N,) the points' ``time_from_start`` in seconds and positions (N, J) in radians (the
    planner's sim convention), columns in ``joint_names`` order."""
    joint_names, times, positions, _ = _trajectory(log_path, topic, index, salvage)
    return joint_names, times, positions


def _trajectory(log_path, topic, index, salvage):
    reader, found = _trajectory_messages(log_path, topic, salvage)
    if not found:
        raise LogError(log_path, f"no {topic} message in this log (topics: "
                                 f"{', '.join(reader.topics()) or 'none'})")
    try:
        m, msg = found[index]
    except IndexError:
        raise LogError(reader.path, f"{topic} has {len(found)} messages; there is no index {index}") from None
    names = [str(n) for n in msg.joint_names]
    times = np.array([_duration_s(pt.time_from_start) for pt in msg.points], dtype=np.float64)
    rows = [list(pt.positions) for pt in msg.points]
    if any(len(r) != len(names) for r in rows):
        raise LogError(reader.path, f"{topic}: a point has a position count different from its "
                                    f"{len(names)} joint names")
    positions = np.array(rows, dtype=np.float64).reshape(len(rows), len(names))
    start = stamp_ns(msg.header.stamp) or m.log_time
    return names, times, positions, start


def recorded_joint_states(log_path, topic: str = JOINT_STATES_TOPIC, joint_names=None, salvage: bool = False):
    """Joint states of the log: ``(joint_names, times_ns, positions)``; times (M,) int64 ns (stamps, or log
    times where a stamp is zero), positions (M, J) in ``joint_names`` order (default: the first message's),
    NaN where a message lacks a joint. Sorted by time."""
    times, rows = [], []
    names = list(joint_names) if joint_names is not None else None
    for m, msg in _decoded(log_path, topic, salvage):
        msg_names = [str(n) for n in msg.name]
        if names is None:
            names = msg_names
        index = {n: k for k, n in enumerate(msg_names)}
        pos = list(msg.position)
        rows.append([pos[index[n]] if n in index and index[n] < len(pos) else np.nan for n in names])
        times.append(stamp_ns(msg.header.stamp) or m.log_time)
    names = names or []
    t = np.array(times, dtype=np.int64)
    q = np.array(rows, dtype=np.float64).reshape(len(rows), len(names))
    order = np.argsort(t, kind="stable")
    return names, t[order], q[order]


def executed_trajectory(log_path, start_ns: int | None = None, trajectory_topic: str = TRAJECTORY_TOPIC,
                        joint_states_topic: str = JOINT_STATES_TOPIC, salvage: bool = False):
    """What the hand did with the log's last trajectory: ``(joint_names, times, positions)`` like
    ``recorded_trajectory``, but each point the measured joint angles at that point's time after `start_ns`
    (when the execution started, ns; default the trajectory's stamp), linear between joint states; joints
    with no measurement (a free base's wrist: the hand has no arm) keep the commanded values. Replayed in the
    simulator (``actions_from_trajectory``), it scores the execution, not the plan."""
    names, times, commanded, stamp_ns = _trajectory(log_path, trajectory_topic, -1, salvage)
    start_ns = stamp_ns if start_ns is None else int(start_ns)
    _, t_ns, measured = recorded_joint_states(log_path, joint_states_topic, names, salvage)
    t = (t_ns - start_ns) / 1e9
    out = commanded.copy()
    for j in range(len(names)):
        ok = np.isfinite(measured[:, j])
        if ok.sum() >= 2:
            out[:, j] = np.interp(times, t[ok], measured[ok, j])
    return names, times, out


def plot_joint_tracking(log_path, out_png, trajectory_topic: str = TRAJECTORY_TOPIC,
                        joint_states_topic: str = JOINT_STATES_TOPIC, salvage: bool = False,
                        before_s: float = 0.5, settle_s: float = 1.0) -> dict:
    """Write a PNG of commanded (the log's last trajectory) vs measured (joint states) angle of each joint,
    and their difference, over the execution window: from `before_s` before the trajectory starts to
    `settle_s` after its last point (the driver's default goal time tolerance), however long the log runs
    around it (minutes of planning came first in a demo's log); return a summary: joints, RMS and max
    |error| per joint over the trajectory's span (where joint states cover it), message counts, the window
    and the path written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log_path = Path(log_path)
    names, times, commanded, start_ns = _trajectory(log_path, trajectory_topic, -1, salvage)
    _, t_meas_ns, measured = recorded_joint_states(log_path, joint_states_topic, names, salvage)
    t_meas = (t_meas_ns - start_ns) / 1e9
    duration = float(times[-1]) if len(times) else 0.0

    rms, worst = {}, {}
    span = (t_meas >= 0.0) & (t_meas <= duration) if len(times) else np.zeros(len(t_meas), bool)
    for j, name in enumerate(names):
        ok = span & np.isfinite(measured[:, j]) if len(t_meas) else np.zeros(0, bool)
        if len(times) and ok.any():
            err = measured[ok, j] - np.interp(t_meas[ok], times, commanded[:, j])
            rms[name], worst[name] = float(np.sqrt(np.mean(err ** 2))), float(np.max(np.abs(err)))
        else:
            rms[name] = worst[name] = float("nan")

    n = len(names)
    cols = 4 if n > 4 else max(n, 1)
    rows_ = max(1, -(-n // cols))
    fig, axes = plt.subplots(rows_, cols, figsize=(3.2 * cols, 2.3 * rows_), sharex=True, squeeze=False)
    lo, hi = -float(before_s), duration + float(settle_s)
    window = (t_meas >= lo) & (t_meas <= hi)
    t_win, q_win = t_meas[window], measured[window]
    for k, ax in enumerate(axes.flat):
        if k >= n:
            ax.axis("off")
            continue
        if len(t_win):
            ax.plot(t_win, q_win[:, k], color="tab:orange", lw=1.2, label="measured")
        ax.plot(times, commanded[:, k], color="tab:blue", lw=1.0, marker=".", ms=3, label="commanded")
        if len(times) and np.isfinite(q_win[:, k]).any():
            err_ax = ax.twinx()
            err_ax.plot(t_win, q_win[:, k] - np.interp(t_win, times, commanded[:, k]), color="tab:red", lw=0.6,
                        alpha=0.6)
            err_ax.tick_params(labelsize=6, colors="tab:red")
        title = names[k]
        if np.isfinite(rms[names[k]]):
            title += f"  rms {rms[names[k]]:.3f}  max {worst[names[k]]:.3f}"
        elif not np.isfinite(q_win[:, k]).any():
            title += "  (not measured)"
        ax.set_title(title, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.set_xlim(lo, hi)
    axes.flat[0].plot([], [], color="tab:red", lw=0.6, label="error (right axis)")
    axes.flat[0].legend(fontsize=7, loc="best")
    for ax in axes[-1]:
        ax.set_xlabel("s from trajectory start (execution window)", fontsize=7)
    for ax in axes[:, 0]:
        ax.set_ylabel("rad", fontsize=7)
    meta = _readers(log_path, salvage)[0].metadata().get("dcubed_run", {})
    what = " ".join(f"{k}={meta[k]}" for k in ("task", "goal", "method") if meta.get(k))
    fig.suptitle(f"{log_path.name}: commanded vs measured joint angles" + (f" ({what})" if what else ""),
                 fontsize=10)
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=90)
    plt.close(fig)
    return {"path": str(out_png), "joints": names, "rms_error": rms, "max_error": worst,
            "commanded_points": int(len(times)), "measured_messages": int(len(t_meas)),
            "measured_in_span": int(span.sum()) if len(t_meas) else 0, "duration_s": duration,
            "window_s": (lo, hi), "measured_in_window": int(window.sum())}
