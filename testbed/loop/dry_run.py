"""Dry runs of `testbed run`: the loop without air, the arms alone, the bus alone.

- `--no-valves`: the mission's loop (start-up, estimator, supervisor, arms) with the valve
  board commanded closed. `ClosedValves` stands in for the mission's modulator: every
  command the loop sends carries zero on-times, so the estimator and the safety stage are
  told what the board really got (no thrust), and it counts the periods in which the
  mission asked for a burn. The backend closes them again at the bus (`valves_closed`).
- `--joints-only`: no camera, no base control; the drives in cyclic synchronous position
  follow a `JointTrajectory` (offsets from the pose at start), the valves commanded closed.
- `--no-camera`: the drives enabled and holding, the valves commanded closed, the
  encoders, the IMU and the other nodes watched: a check of the bus.

Both loops without a mission (`dry_loop`) end at the trajectory's end or `duration`, on the
hardware e-stop, a drive fault, or a stop request; what they measured is in `DryRunEnd`.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from testbed.config import JOINT_NAMES, TestbedConfig
from testbed.control.modulation import SigmaDeltaModulator
from testbed.drivers import bringup
from testbed.drivers.canio import CanMeasurements
from testbed.loop.timing import FixedRateScheduler
from testbed.messages import JointCommand, JointMode, ValveCommand

DRY_RUNS = ("no_valves", "joints_only", "no_camera")
# The built-in trajectory: each joint out by this and back, smoothly (zero rate at both ends).
BUILTIN_AMPLITUDE = math.radians(5.0)
BUILTIN_DURATION = 10.0  # s


class ClosedValves:
    """The mission's modulator with the board commanded closed: the same modulation (so
    `asked` counts the periods the mission wanted a burn in), zero on-times out."""

    def __init__(self, modulator: SigmaDeltaModulator):
        self.modulator = modulator
        self.asked = 0  # valve periods in which the mission's modulation asked for a burn

    def reset(self) -> None:
        self.modulator.reset()

    def update(self, t_start: float, thrusts: np.ndarray, force_scale: np.ndarray | None = None) -> ValveCommand:
        cmd = self.modulator.update(t_start, thrusts, force_scale)
        on = np.asarray(cmd.on_times, float)
        self.asked += int(bool((on > 0).any()))
        return ValveCommand(cmd.t, np.zeros_like(on), cmd.period)


class TrajectoryError(ValueError):
    """A joint trajectory file that cannot be followed; the message names file and line."""


@dataclass(frozen=True)
class JointTrajectory:
    """Joint offsets from the pose at start (rad) at times from the start (s), linearly
    interpolated; held at the last point."""

    t: np.ndarray  # (n,), s, from 0, increasing
    offsets: np.ndarray  # (n, 4), rad, JOINT_NAMES order
    source: str = "built-in"

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def at(self, t: float) -> np.ndarray:
        return np.array([np.interp(t, self.t, self.offsets[:, i]) for i in range(len(JOINT_NAMES))])

    @classmethod
    def builtin(cls) -> JointTrajectory:
        """Every joint out by BUILTIN_AMPLITUDE and back over BUILTIN_DURATION, (1 - cos)/2 shaped."""
        t = np.linspace(0.0, BUILTIN_DURATION, 101)
        s = BUILTIN_AMPLITUDE * (1.0 - np.cos(2.0 * math.pi * t / BUILTIN_DURATION)) / 2.0
        return cls(t, np.repeat(s[:, None], len(JOINT_NAMES), axis=1))

    @classmethod
    def from_csv(cls, path: Path) -> JointTrajectory:
        """A CSV with the header `t,theta1,theta2,theta1p,theta2p` (s, rad offsets from the
        pose at start), times from 0, increasing."""
        try:
            text = Path(path).read_text()
        except OSError as e:
            raise TrajectoryError(f"{path}: {e.strerror or e}") from None
        rows = list(csv.reader(text.splitlines()))
        want = ["t", *JOINT_NAMES]
        if not rows or [c.strip() for c in rows[0]] != want:
            raise TrajectoryError(f"{path}: line 1: the header must be {','.join(want)}")
        t, q = [], []
        for n, row in enumerate(rows[1:], start=2):
            if not any(c.strip() for c in row):
                continue
            if len(row) != len(want):
                raise TrajectoryError(f"{path}: line {n}: {len(row)} columns, the header has {len(want)}")
            try:
                vals = [float(c) for c in row]
            except ValueError:
                raise TrajectoryError(f"{path}: line {n}: not numbers: {','.join(row)}") from None
            if not all(math.isfinite(v) for v in vals):
                raise TrajectoryError(f"{path}: line {n}: not finite: {','.join(row)}")
            if (not t and vals[0] != 0.0) or (t and vals[0] <= t[-1]):
                raise TrajectoryError(f"{path}: line {n}: t = {vals[0]:g} s: times start at 0 and increase")
            t.append(vals[0])
            q.append(vals[1:])
        if len(t) < 2:
            raise TrajectoryError(f"{path}: fewer than two points")
        return cls(np.array(t), np.array(q), str(path))


@dataclass
class DryRunEnd:
    """What a dry run without a mission measured (the result JSON's `dry_run`)."""

    mode: str
    reason: str  # done / estop / drive_fault: ... / startup: ... / sigterm / sigint
    t_run: float = 0.0  # s from the drives enabled to the end
    ticks: int = 0
    joint_samples: int = 0  # ticks with every joint's sample valid
    gyro_samples: int = 0
    gyro_rate_hz: float | None = None
    valve_commands: int = 0  # all closed
    max_tracking_error: dict[str, float] = field(default_factory=dict)  # rad, measured - commanded
    clipped: int = 0  # trajectory points pulled in to the soft limits

    @property
    def completed(self) -> bool:
        return self.reason == "done"


def dry_loop(cfg: TestbedConfig, io, mode: str, duration: float, *, trajectory: JointTrajectory | None = None,
             stop: Callable[[], str | None] = lambda: None, enable_timeout: float = 3.0) -> DryRunEnd:
    """`--joints-only` (with `trajectory`) or `--no-camera` (drives holding) on `io` (the
    hardware backend: `start`, `measurements`, `send_joint`, `send_valves`, `advance`).
    The caller closes `io` (the drives' orderly shutdown)."""
    res = DryRunEnd(mode, "done")
    n = len(cfg.thrusters.valve)
    sched = FixedRateScheduler.from_config(cfg)
    try:
        io.start(io.now())
    except Exception as e:  # noqa: BLE001 - a drive that does not answer: named, as the mission's start-up
        res.reason = f"startup: bus and drives: {e}"
        return res
    if not bringup.wait_enabled(io, timeout=enable_timeout):
        res.reason = f"startup: the drives did not enable within {enable_timeout:g} s"
        return res
    m = bringup.fresh_sample(io)
    q0 = m.joints.position.copy()
    lo, hi = np.array([bringup.soft_limits(cfg, j) for j in JOINT_NAMES]).T
    t0 = io.now()
    err = np.zeros(len(JOINT_NAMES))
    last = q0  # the position command of the tick before: what this tick's sample answers
    gyro_t: list[float] = []
    k = 0
    while True:
        t = io.now()
        if trajectory is not None and t - t0 > trajectory.duration or trajectory is None and t - t0 >= duration:
            break
        m: CanMeasurements = io.measurements(t)
        why = _stop_reason(io, m, t) or stop()
        if why is not None:
            res.reason = why
            break
        if trajectory is not None:
            want = q0 + trajectory.at(t - t0)
            pos = np.clip(want, lo, hi)
            res.clipped += int(bool((pos != want).any()))
            if m.joints.valid.all():
                err = np.maximum(err, np.abs(m.joints.position - last))
            io.send_joint(JointCommand(t, JointMode.POSITION, np.zeros(len(JOINT_NAMES)), pos))
            last = pos
        else:
            io.send_joint(bringup.hold(t, m))
        if sched.is_due("valves", k):
            io.send_valves(ValveCommand(t, np.zeros(n), cfg.thrusters.pwm_period))
            res.valve_commands += 1
        res.joint_samples += int(bool(m.joints.valid.all()))
        gyro_t += [g.t for g in m.gyro]
        k += 1
        io.advance(t + sched.period)
    io.send_valves(ValveCommand(io.now(), np.zeros(n), cfg.thrusters.pwm_period))
    res.valve_commands += 1
    res.ticks, res.t_run = k, io.now() - t0
    res.gyro_samples = len(gyro_t)
    if len(gyro_t) > 1 and gyro_t[-1] > gyro_t[0]:
        res.gyro_rate_hz = (len(gyro_t) - 1) / (gyro_t[-1] - gyro_t[0])
    if trajectory is not None:
        res.max_tracking_error = {j: float(e) for j, e in zip(JOINT_NAMES, err, strict=True)}
    return res


def _stop_reason(io, m: CanMeasurements, t: float) -> str | None:
    if m.estop is not None and m.estop.pressed:
        return "estop"
    faults = [f"{j}: {f}" for j, f in zip(JOINT_NAMES, io.nodes.drives.health(t).active_faults, strict=True)
              if f is not None]
    return f"drive_fault: {'; '.join(faults)}" if faults else None


__all__ = ["DRY_RUNS", "ClosedValves", "DryRunEnd", "JointTrajectory", "TrajectoryError", "dry_loop"]
