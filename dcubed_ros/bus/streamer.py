"""Trajectory validation, interpolation and the control loop that streams positions to the hand.

Nothing here knows ROS: ``leap_driver`` turns messages into ``validate_trajectory`` calls and wires the
``HandController`` callbacks to topics, the action and diagnostics.

* ``validate_trajectory``: names, counts, finite values, strictly increasing times, joint limits (reject,
  or clamp with a warning naming each joint). Base joints (``base_*``) and the other hand's joints are
  left out with a warning: the real LEAP hand has no arm. A rejected trajectory raises
  ``TrajectoryRejected`` with an ``ExecuteTrajectory`` result code; nothing has been sent.
* ``interpolate``: linear in joint space between points by ``time_from_start``, starting from the
  position commanded when the trajectory starts (as FollowJointTrajectory does when the first point
  is later than 0).
* ``HandController``: a thread at the control rate (default 100 Hz, absolute deadlines) that writes the
  desired positions (through the client's clamp and speed limit), reads the motors, reports the state,
  checks path/goal tolerances, polls hardware errors, and handles faults: a silent motor, a disconnect
  or a hardware error stops the trajectory, holds every motor at its last commanded position, reports
  the motors by name, and (silent motors, a whole bus gone quiet, persistent corrupt packets, a
  disconnect) retries until the bus answers again: the port is reopened, the motors that lost their
  settings (power cut) are configured again holding where they are, and streaming resumes;
* its log is for a person: one line per change of state (streaming -> fault -> retrying -> streaming)
  naming the motors, a summary while retrying at most every ``summary_period_s``, and transient errors
  summed up the same way (``repeat_log``), never a line per control cycle;
* heat: Present Temperature read at a low rate (``thermal``), a warning and then a lower current cap
  for a motor near its Temperature Limit.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..hand import JOINT_NAMES, LOWER, NUM_JOINTS, UPPER, conversions, joint_names
from .errors import (BusDisconnected, BusError, CommunicationError, HardwareFault, MotorNotResponding,
                     motor_label, motors_label)
from .repeat_log import RepeatLog
from .thermal import DERATE, RESTORE, WARN, ThermalConfig, ThermalGuard

log = logging.getLogger("dcubed_ros.bus.streamer")

# Result codes, equal to dcubed_msgs/action/ExecuteTrajectory's (a test checks they agree).
SUCCESSFUL = 0
INVALID_GOAL = -1
INVALID_JOINTS = -2
OLD_HEADER_TIMESTAMP = -3
PATH_TOLERANCE_VIOLATED = -4
GOAL_TOLERANCE_VIOLATED = -5
HARDWARE_FAULT = -6
CANCELLED = -7

BASE_JOINT_PREFIX = "base_"
# Consecutive corrupt reads tolerated before a communication fault stops a trajectory.
MAX_CONSECUTIVE_COMM_ERRORS = 3


class TrajectoryRejected(ValueError):
    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code
        self.message = message


@dataclass
class TrajectoryPlan:
    """A validated trajectory in motor order: ``positions[k]`` (16, sim rad) at ``times[k]`` (s)."""
    times: np.ndarray
    positions: np.ndarray
    ignored_joints: list = field(default_factory=list)
    warnings: list = field(default_factory=list)

    @property
    def duration(self) -> float:
        return float(self.times[-1])


def is_base_joint(name: str) -> bool:
    bare = name.split("left_", 1)[1] if name.startswith("left_") else name
    return bare.startswith(BASE_JOINT_PREFIX)


def validate_trajectory(names, times, positions, *, side: str = "right", clamp: bool = False,
                        max_joint_speed: float = 0.0) -> TrajectoryPlan:
    """Check a trajectory and put it in motor order. ``times`` are seconds from start, one per point;
    ``positions`` one sequence per point, in the order of ``names``."""
    names = list(names)
    ours = joint_names(side)
    other = joint_names("left" if side == "right" else "right")
    if not names:
        raise TrajectoryRejected(INVALID_JOINTS, "trajectory has no joint names")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise TrajectoryRejected(INVALID_JOINTS, f"joint names repeated: {', '.join(dup)}")
    unknown = [n for n in names if n not in ours and n not in other and not is_base_joint(n)]
    if unknown:
        raise TrajectoryRejected(INVALID_JOINTS, f"not joints of the LEAP hand: {', '.join(unknown)}")
    missing = [n for n in ours if n not in names]
    if missing:
        raise TrajectoryRejected(INVALID_JOINTS, f"trajectory lacks hand joints: {', '.join(missing)}")
    if len(times) == 0 or len(positions) == 0:
        raise TrajectoryRejected(INVALID_GOAL, "trajectory has no points")
    if len(times) != len(positions):
        raise TrajectoryRejected(INVALID_GOAL, f"{len(times)} times for {len(positions)} points")
    for k, row in enumerate(positions):
        if len(row) != len(names):
            raise TrajectoryRejected(INVALID_JOINTS, f"point {k} has {len(row)} positions for {len(names)} joint names")
    t = np.asarray(times, dtype=np.float64)
    if not np.all(np.isfinite(t)):
        raise TrajectoryRejected(INVALID_GOAL, "time_from_start is not finite")
    if t[0] < 0:
        raise TrajectoryRejected(INVALID_GOAL, f"point 0 has negative time_from_start {t[0]}")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        raise TrajectoryRejected(INVALID_GOAL, f"time_from_start not strictly increasing at point {k} "
                                               f"({t[k]:.4f} s after {t[k - 1]:.4f} s)")
    all_q = np.asarray(positions, dtype=np.float64)
    index = [names.index(n) for n in ours]
    q = all_q[:, index]
    if not np.all(np.isfinite(q)):
        k, j = np.argwhere(~np.isfinite(q))[0]
        raise TrajectoryRejected(INVALID_GOAL, f"point {k}: {JOINT_NAMES[j]} is {q[k, j]}")
    warnings = []
    ignored = [n for n in names if n not in ours]
    if ignored:
        warnings.append("executing the fingers only; ignoring joints the LEAP hand does not have here: "
                        + ", ".join(ignored))
    below, above = q < LOWER - 1e-9, q > UPPER + 1e-9
    if below.any() or above.any():
        out = []
        for j in np.flatnonzero((below | above).any(axis=0)):
            worst = q[:, j].min() if below[:, j].any() else q[:, j].max()
            out.append(f"{JOINT_NAMES[j]} (motor {j}) reaches {worst:.4f} rad, limits [{LOWER[j]}, {UPPER[j]}]")
        if not clamp:
            raise TrajectoryRejected(INVALID_GOAL, "outside the joint limits: " + "; ".join(out))
        warnings.append("clamped to the joint limits: " + "; ".join(out))
        q = np.clip(q, LOWER, UPPER)
    if max_joint_speed and len(t) > 1:
        speed = np.abs(np.diff(q, axis=0)) / np.diff(t)[:, None]
        j = int(np.argmax(speed.max(axis=0)))
        if speed[:, j].max() > max_joint_speed:
            warnings.append(f"{JOINT_NAMES[j]} needs {speed[:, j].max():.2f} rad/s, above the speed limit "
                            f"{max_joint_speed} rad/s: the hand will lag behind the trajectory")
    return TrajectoryPlan(t, q, ignored, warnings)


def interpolate(plan: TrajectoryPlan, t: float, start: np.ndarray | None = None) -> np.ndarray:
    """Desired positions at ``t`` s; before the first point, from ``start`` (if given) at t = 0."""
    times, q = plan.times, plan.positions
    if start is not None and times[0] > 0:
        times = np.concatenate(([0.0], times))
        q = np.vstack((start[None], q))
    if t <= times[0]:
        return q[0].copy()
    if t >= times[-1]:
        return q[-1].copy()
    k = int(np.searchsorted(times, t, side="right"))
    a = (t - times[k - 1]) / (times[k] - times[k - 1])
    return (1.0 - a) * q[k - 1] + a * q[k]


class Execution:
    """One trajectory being streamed. ``done`` is set when it ends; then ``code``/``message`` say how."""

    def __init__(self, plan: TrajectoryPlan, start_time: float, path_tolerance: float, goal_tolerance: float,
                 goal_time_tolerance: float, source: str):
        self.plan = plan
        self.start_time = start_time
        self.path_tolerance = path_tolerance
        self.goal_tolerance = goal_tolerance
        self.goal_time_tolerance = goal_time_tolerance
        self.source = source
        self.start_q: np.ndarray | None = None
        self.done = threading.Event()
        self.code: int | None = None
        self.message = ""
        self.desired: np.ndarray | None = None
        self.actual: np.ndarray | None = None
        self.progress = 0.0
        self.feedback_seq = 0

    def finish(self, code: int, message: str = "") -> None:
        if self.done.is_set():
            return
        self.code, self.message = code, message
        self.done.set()

    def wait(self, timeout: float | None = None) -> bool:
        return self.done.wait(timeout)


@dataclass
class ControllerStatus:
    level: str = "ok"   # ok, warn, error
    state: str = "starting"  # starting, streaming, fault, retrying, stopped
    message: str = ""
    fault_motors: tuple = ()
    since: float = field(default=0.0, compare=False)  # clock time the fault began (fault, retrying)
    tries: int = field(default=0, compare=False)      # recovery attempts so far in this fault


def tries_text(n: int) -> str:
    return f"{n} {'try' if n == 1 else 'tries'}"


def motors_text(ids) -> str:
    """The motors by name, in order ('all 16 motors' for the whole hand)."""
    return motors_label(sorted(ids))


class HandController:
    def __init__(self, client, rate_hz: float = 100.0, error_poll_hz: float = 5.0, reconnect_period_s: float = 0.5,
                 default_goal_tolerance: float = 0.05, default_goal_time_tolerance: float = 1.0,
                 on_state=None, on_status=None, on_done=None, clock=time.monotonic, period_log: int = 0,
                 summary_period_s: float = 5.0, thermal: ThermalConfig | None = None):
        self.client = client
        self.period = 1.0 / float(rate_hz)
        self.error_poll_period = 1.0 / error_poll_hz if error_poll_hz > 0 else None
        self.reconnect_period = reconnect_period_s
        self.default_goal_tolerance = default_goal_tolerance
        self.default_goal_time_tolerance = default_goal_time_tolerance
        self.on_state = on_state or (lambda state: None)
        self.on_status = on_status or (lambda status: None)
        self.on_done = on_done or (lambda execution: None)
        self.clock = clock
        self._mx = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.active: Execution | None = None
        self.target: np.ndarray | None = None
        self.status = ControllerStatus()
        self.lost: dict[int, str] = {}     # motors that give no (good) answer -> why
        self.faulted: dict[int, int] = {}  # hardware error bits per motor
        self.disconnected = ""             # why the serial port is gone ("" while it is there)
        self.summary_period = float(summary_period_s)
        self._repeats = RepeatLog(log, summary_period_s)
        self._fault_since: float | None = None
        self._tries = 0
        self._next_retry = 0.0
        self._next_summary = 0.0
        self._next_poll = 0.0
        self._comm_errors = 0
        self.thermal = ThermalGuard(thermal if thermal is not None else ThermalConfig())
        tp = self.thermal.config.poll_hz
        self.temperature_period = 1.0 / tp if tp > 0 else None
        self._next_temperature = 0.0
        self.last_state = None
        self.ticks = 0
        self.tick_times: list[float] | None = [] if period_log else None
        self._period_log = period_log

    # --- life cycle ---------------------------------------------------------------------------------------

    def start(self) -> None:
        """Start streaming (the client must be started: motors configured, holding)."""
        with self._mx:
            # Holding writes nothing, so the first step after a pause must not use the whole pause for
            # the speed limit: two periods at most.
            self.client.config.speed_limit_max_dt = 2.0 * self.period
            if self.client.commanded is not None:
                self.target = self.client.commanded.copy()
            self._set_status("ok", "streaming", "streaming")
        self._thread = threading.Thread(target=self._run, name="leap_hand_control", daemon=True)
        self._thread.start()

    def stop(self, release: bool = False) -> None:
        """Stop the loop; the hand holds its last command (or goes limp with ``release``)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        with self._mx:
            if self.active is not None:
                self.active.finish(CANCELLED, "driver shutting down")
                self.active = None
        try:
            self.client.shutdown(release=release)
        except BusError as e:
            log.warning("shutdown: %s", e)
        self._set_status("ok", "stopped", "released" if release else "holding position")

    # --- commands (any thread) ----------------------------------------------------------------------------

    def execute(self, plan: TrajectoryPlan, path_tolerance: float = 0.0, goal_tolerance: float = 0.0,
                goal_time_tolerance: float = 0.0, start_delay: float = 0.0, source: str = "action") -> Execution:
        """Stream ``plan`` (validated); a running trajectory is cancelled. Returns at once."""
        exe = Execution(plan, self.clock() + max(0.0, start_delay), path_tolerance,
                        goal_tolerance if goal_tolerance > 0 else self.default_goal_tolerance,
                        goal_time_tolerance if goal_time_tolerance > 0 else self.default_goal_time_tolerance,
                        source)
        with self._mx:
            fault = self._fault_text()
            if fault:
                exe.finish(HARDWARE_FAULT, fault)
                return exe
            self._preempt("preempted by a new trajectory")
            self.active = exe
        return exe

    def command(self, q) -> None:
        """Direct position command (sim rad, motor order); cancels a running trajectory."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (NUM_JOINTS,) or not np.all(np.isfinite(q)):
            raise ValueError(f"expected {NUM_JOINTS} finite joint positions")
        with self._mx:
            self._preempt("preempted by a direct command")
            self.target = np.clip(q, LOWER, UPPER)

    def cancel(self, exe: Execution | None = None, message: str = "cancelled") -> None:
        with self._mx:
            if self.active is not None and (exe is None or exe is self.active):
                self._hold_here()
                self.active.finish(CANCELLED, message)
                self._done(self.active)
                self.active = None

    def hold(self) -> None:
        """Stop any trajectory; hold the last commanded position."""
        self.cancel(message="hold requested")
        with self._mx:
            self._hold_here()

    def set_torque(self, enabled: bool) -> None:
        with self._mx:
            self._preempt("torque " + ("on" if enabled else "off"))
            self.client.set_torque(enabled)
            self._hold_here()

    def reboot_faulted(self) -> list[int]:
        """Reboot motors in hardware error (clears the shutdown) and hold where they are."""
        with self._mx:
            ids = sorted(self.faulted)
            if ids:
                self.client.reboot(ids)
                self.faulted.clear()
                self._hold_here()
                log.info("rebooted %s: holding where they are", motors_text(ids))
                self._update_status()
            return ids

    @property
    def silent(self) -> set[int]:
        return set(self.lost)

    def _preempt(self, message: str) -> None:
        if self.active is not None:
            self.active.finish(CANCELLED, message)
            self._done(self.active)
            self.active = None

    def _hold_here(self) -> None:
        if self.client.commanded is not None:
            self.target = self.client.commanded.copy()

    def _done(self, exe: Execution) -> None:
        try:
            self.on_done(exe)
        except Exception:  # noqa: BLE001 (a callback must not kill the loop)
            log.exception("on_done callback")

    # --- status -------------------------------------------------------------------------------------------

    def _fault_text(self) -> str:
        parts = []
        if self.disconnected:
            parts.append(f"bus disconnected ({self.disconnected})")
        reasons: dict[str, list[int]] = {}
        for i, why in self.lost.items():
            reasons.setdefault(why, []).append(i)
        for why, ids in reasons.items():
            parts.append(f"{why} from {motors_text(ids)}")
        if self.faulted:
            parts.append(str(HardwareFault(self.faulted)))
        return "; ".join(parts)

    def _set_status(self, level: str, state: str, message: str) -> None:
        motors = tuple(sorted(set(self.lost) | set(self.faulted)))
        new = ControllerStatus(level, state, message, motors, self._fault_since or 0.0, self._tries)
        changed = new != self.status
        self.status = new
        if changed:
            try:
                self.on_status(new)
            except Exception:  # noqa: BLE001
                log.exception("on_status callback")

    def _update_status(self) -> None:
        fault = self._fault_text()
        if not fault:
            self._fault_since = None
            self._set_status("ok", "streaming", "streaming")
        elif (self.disconnected or self.lost) and self._tries > 0:
            self._set_status("error", "retrying", fault)
        else:
            self._set_status("error", "fault", fault)

    def _fault(self, now: float, what: str) -> None:
        """A new fault: stop the trajectory (HARDWARE_FAULT), hold the last command, say so in one line."""
        self._hold_here()
        if self._fault_since is None:
            self._fault_since = now
            self._tries = 0
            self._next_summary = now + self.summary_period
        exe, self.active = self.active, None
        log.error("hand bus fault: %s%s; holding the goal positions", what, "; trajectory stopped" if exe else "")
        self._update_status()  # before the trajectory's end is told: whoever waits on it sees the fault
        if exe is not None:
            exe.finish(HARDWARE_FAULT, what)
            self._done(exe)

    def _lose(self, now: float, ids, why: str, what: str) -> None:
        for i in ids:
            self.lost[i] = why
        self._next_retry = now + self.reconnect_period
        self._fault(now, what)

    # --- recovery -----------------------------------------------------------------------------------------

    def _retry(self, now: float) -> None:
        """One attempt to get the lost part of the bus back (at most every ``reconnect_period``)."""
        self._next_retry = now + self.reconnect_period
        self._tries += 1
        reopened = False
        try:
            if self.disconnected:
                self.client.open()
                self.disconnected, reopened = "", True
                for i in self.client.ids:
                    self.lost.setdefault(i, "no answer")
            back = self.client.census(sorted(self.lost))
            configured, errors = self.client.recover(back) if back else ([], {})
        except BusDisconnected as e:
            self.disconnected = str(e)
            self._still_retrying(now)
            return
        except BusError as e:
            self._repeats.note("recover", logging.WARNING, f"hand bus: recovery attempt failed: {e}", now)
            self._still_retrying(now)
            return
        for i in back:
            self.lost.pop(i, None)
            self.faulted.pop(i, None)  # a motor that booted again has no hardware error left
        self.faulted.update(errors)
        if back or reopened:
            self._back(now, back, configured)
        else:
            self._still_retrying(now)

    def _back(self, now: float, back, configured) -> None:
        self._hold_here()
        how = []
        if configured:
            how.append(f"configured again (they had lost their settings): {motors_text(configured)}")
        kept = [i for i in back if i not in configured and i not in self.faulted]
        if kept:
            how.append(f"kept their settings: {motors_text(kept)}")
        rest = self._fault_text()
        if rest:
            log.warning("hand bus: %s answer again%s; still %s", motors_text(back) if back else "the port is back",
                        "; " + "; ".join(how) if how else "", rest)
        else:
            took = self.clock() - (self._fault_since if self._fault_since is not None else now)
            log.info("hand bus streaming again, %.1f s after the fault (%s)%s", took, tries_text(self._tries),
                     ": " + "; ".join(how) if how else "")
            self._tries = 0
        self._update_status()

    def _still_retrying(self, now: float) -> None:
        first = self.status.state != "retrying"
        self._update_status()
        if first:
            log.warning("hand bus retrying every %.1f s: %s", self.reconnect_period, self._fault_text())
            self._next_summary = now + self.summary_period
        elif now >= self._next_summary:
            self._next_summary = now + self.summary_period
            log.warning("hand bus still retrying, %.0f s after the fault (%s): %s",
                        now - (self._fault_since or now), tries_text(self._tries), self._fault_text())

    # --- heat ---------------------------------------------------------------------------------------------

    def _watch_heat(self, temperatures: dict[int, int]) -> None:
        cfg = self.thermal.config
        for ev in self.thermal.update(temperatures, self.client.temperature_limits):
            name = motor_label(ev.motor)
            if ev.kind == WARN:
                log.warning("%s is at %d degC, %d degC below its Temperature Limit of %d degC (it shuts itself "
                            "down there)", name, ev.temperature, ev.limit - ev.temperature, ev.limit)
            elif ev.kind == DERATE:
                full = self.client.config.current_limit_ma
                lower = min(int(cfg.derate_current_ma), full)
                self.client.set_current_cap([ev.motor], lower)
                log.warning("%s is at %d degC (limit %d degC): current cap lowered from %d to %d mA until it "
                            "cools below %.0f degC", name, ev.temperature, ev.limit, full, lower,
                            ev.threshold - cfg.hysteresis_c)
            elif ev.kind == RESTORE:
                self.client.set_current_cap([ev.motor], None)
                log.info("%s cooled to %d degC: current cap back to %d mA", name, ev.temperature,
                         self.client.config.current_limit_ma)

    def _polls(self, now: float, ids) -> None:
        """Hardware Error Status at ``error_poll_hz``, Present Temperature at the thermal rate; never both
        in one cycle, so a cycle costs one extra transfer at most."""
        if self.error_poll_period and now >= self._next_poll:
            self._next_poll = now + self.error_poll_period
            self.client.check_hardware(ids)
        else:
            self._poll_heat(now, ids)

    def _poll_heat(self, now: float, ids) -> None:
        if self.temperature_period and now >= self._next_temperature:
            self._next_temperature = now + self.temperature_period
            self._watch_heat(self.client.read_temperatures(ids))

    # --- the loop -----------------------------------------------------------------------------------------

    def _run(self) -> None:
        next_t = self.clock()
        while not self._stop.is_set():
            now = self.clock()
            if now < next_t:
                if self._stop.wait(next_t - now):
                    break
                now = self.clock()
            if self.tick_times is not None:
                self.tick_times.append(now)
                if len(self.tick_times) > self._period_log:
                    del self.tick_times[:len(self.tick_times) - self._period_log]
            try:
                self.tick(now)
            except Exception as e:  # noqa: BLE001 (keep streaming; report, once per summary period)
                self._repeats.note("loop", logging.ERROR, f"control loop: {e!r}", now)
                log.debug("control loop", exc_info=True)
            next_t += self.period
            if next_t < self.clock() - self.period:
                next_t = self.clock()  # overran by more than a period: do not try to catch up

    def tick(self, now: float) -> None:
        """One control cycle (the loop calls it at the control rate; tests may call it directly)."""
        with self._mx:
            self.ticks += 1
            self._repeats.flush(now)
            if (self.disconnected or self.lost) and now >= self._next_retry:
                self._retry(now)
            if self.disconnected:
                return
            ids = tuple(i for i in self.client.ids if i not in self.lost)
            if not ids:
                return  # the whole bus is quiet: nothing to write to or read until it answers again
            desired, exe = self._desired(now)
            try:
                if desired is not None and self._changed(desired):
                    self.client.write_positions(desired)
                state = self.client.read_state(ids)
                self._polls(now, ids)
                self._comm_errors = 0
            except BusDisconnected as e:
                self.disconnected = str(e)
                self._next_retry = now + self.reconnect_period
                self._fault(now, f"bus disconnected: {e}")
                return
            except MotorNotResponding as e:
                self._lose(now, e.motor_ids, "no answer", str(e))
                return
            except HardwareFault as e:
                new = {i: b for i, b in e.bits.items() if self.faulted.get(i) != b}
                self.faulted.update(e.bits)
                if getattr(e, "state", None) is not None:
                    self._publish(e.state)
                if new or self.active is not None:
                    self._fault(now, str(HardwareFault(new or e.bits)))
                try:
                    self._poll_heat(now, ids)  # a motor shut down for heat: watch it cool
                except BusError as heat_error:
                    self._repeats.note("heat", logging.WARNING, f"hand bus: temperature read: {heat_error}", now)
                return
            except CommunicationError as e:
                self._comm_errors += 1
                if self._comm_errors >= MAX_CONSECUTIVE_COMM_ERRORS:
                    self._lose(now, e.motor_ids or ids, "no good status packet",
                               f"{e} ({self._comm_errors} cycles running)")
                else:
                    self._repeats.note("comm", logging.WARNING, f"hand bus: {e} (cycle skipped)", now)
                return
            self._publish(state)
            if exe is not None:
                self._check_tolerances(exe, now, desired, state)

    def _changed(self, desired: np.ndarray) -> bool:
        """Whether ``desired`` (clamped) differs from the last command by half a tick or more: while holding,
        nothing is written (the motors hold their Goal Position by themselves)."""
        last = self.client.commanded
        if last is None:
            return True
        return bool(np.max(np.abs(np.clip(desired, LOWER, UPPER) - last)) >= 0.5 * conversions.RAD_PER_TICK)

    def _publish(self, state) -> None:
        self.last_state = state
        try:
            self.on_state(state)
        except Exception:  # noqa: BLE001
            log.exception("on_state callback")

    def _desired(self, now: float):
        exe = self.active
        if exe is None:
            return self.target, None
        t = now - exe.start_time
        if exe.start_q is None:
            if t < 0:
                return self.target, None
            exe.start_q = self.client.commanded.copy() if self.client.commanded is not None else None
        desired = interpolate(exe.plan, t, exe.start_q)
        self.target = desired
        return desired, exe

    def _check_tolerances(self, exe: Execution, now: float, desired: np.ndarray, state) -> None:
        if len(state.ids) != NUM_JOINTS:
            return
        actual = state.position
        err = desired - actual
        t = now - exe.start_time
        exe.desired, exe.actual = desired, actual
        exe.progress = min(1.0, max(0.0, t / exe.plan.duration)) if exe.plan.duration > 0 else 1.0
        exe.feedback_seq += 1
        worst = int(np.argmax(np.abs(err)))
        if exe.path_tolerance > 0 and t <= exe.plan.duration and abs(err[worst]) > exe.path_tolerance:
            self._end(exe, PATH_TOLERANCE_VIOLATED,
                      f"{JOINT_NAMES[worst]} (motor {worst}) is {err[worst]:+.4f} rad from the trajectory at "
                      f"t = {t:.3f} s (path tolerance {exe.path_tolerance} rad)")
            return
        if t >= exe.plan.duration:
            final_err = exe.plan.positions[-1] - actual
            worst = int(np.argmax(np.abs(final_err)))
            if abs(final_err[worst]) <= exe.goal_tolerance:
                self._end(exe, SUCCESSFUL, "")
            elif t > exe.plan.duration + exe.goal_time_tolerance:
                self._end(exe, GOAL_TOLERANCE_VIOLATED,
                          f"{JOINT_NAMES[worst]} (motor {worst}) ended {final_err[worst]:+.4f} rad from its goal "
                          f"(goal tolerance {exe.goal_tolerance} rad, {exe.goal_time_tolerance} s after the end)")

    def _end(self, exe: Execution, code: int, message: str) -> None:
        if code != SUCCESSFUL:
            self._hold_here()
        else:
            self.target = exe.plan.positions[-1].copy()
        exe.finish(code, message)
        if self.active is exe:
            self.active = None
        self._done(exe)


def period_errors(tick_times, period: float) -> np.ndarray:
    """|actual period - nominal| of a list of loop tick times (s)."""
    t = np.asarray(tick_times, dtype=np.float64)
    return np.abs(np.diff(t) - period)


__all__ = ["CANCELLED", "GOAL_TOLERANCE_VIOLATED", "HARDWARE_FAULT", "INVALID_GOAL", "INVALID_JOINTS",
           "OLD_HEADER_TIMESTAMP", "PATH_TOLERANCE_VIOLATED", "SUCCESSFUL", "Execution", "HandController",
           "TrajectoryPlan", "TrajectoryRejected", "interpolate", "is_base_joint", "motor_label",
           "period_errors", "validate_trajectory"]
