"""Joint SI units <-> a CiA 402 drive's units: the one place they are converted.

Both sides of the wire use it: the master (`cia402`) to command and read a drive, the mock
drives (`mocksim`) to act on the same numbers, so they cannot disagree.

A drive reports and takes, per `[[drives]]` entry of the config:

- position (0x6064, 0x607A, 0x607D, 0x607C) in encoder counts at the motor:
  counts = polarity · (θ − position_offset) · gear · counts_per_rev / 2π;
- velocity (0x606C, 0x6080, 0x6099) in its velocity unit (0x60A9) at the motor: counts/s,
  rpm, 0.1 rpm ... or a factor (drive units per count/s); acceleration (0x6085, 0x609A)
  in that unit per second;
- torque (0x6071, 0x6072, 0x6077, 0x60B2) in per-mille of the drive's own motor rated
  torque 0x6076 (mN m at the motor), so 1000 ‰ at the joint is
  rated_torque = 0x6076 · torque_constant (joint N m per motor N m: the gear ratio times
  its efficiency).

The polarity turns position, velocity and torque together, so the drive's own loops
never see a sign the other two do not share (the drive's 0x607E is written 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from testbed.config import DriveConfig

#: 0x60A9 SI unit velocity per unit name (CiA 402 / ETG.6010 notation: prefix, numerator,
#: denominator, 0): 0xB4 revolution, 0xB5 increment; 0x47 minute, 0x03 second.
VELOCITY_UNIT_CODES: dict[str, int] = {
    "counts/s": 0x00B5_0300,
    "rpm": 0x00B4_4700,
    "0.1rpm": 0xFFB4_4700,
    "0.01rpm": 0xFEB4_4700,
    "0.001rpm": 0xFDB4_4700,
}
_RPM_PER_UNIT = {"rpm": 1.0, "0.1rpm": 0.1, "0.01rpm": 0.01, "0.001rpm": 0.001}


def velocity_unit_name(code: int) -> str:
    """A 0x60A9 value as a unit name ("rpm"), or its hex when it is none of the known ones."""
    for name, c in VELOCITY_UNIT_CODES.items():
        if c == code:
            return name
    return f"0x{code:08X}"


@dataclass(frozen=True)
class DriveScaling:
    """Joint SI units <-> the units of one drive (see the module docstring)."""

    counts_per_rad: float  # motor counts per joint radian: gear · counts_per_rev / 2π
    rated_torque: float  # N m at the joint = 1000 per-mille
    max_torque: float  # N m at the joint
    polarity: int = 1
    position_offset: float = 0.0  # rad: the joint angle at count 0
    velocity_per_count_s: float = 1.0  # drive velocity units per motor count/s

    @classmethod
    def from_config(cls, d: DriveConfig, rated_torque: float | None = None) -> DriveScaling:
        """The scaling of one drive; `rated_torque` (N m at the joint) from the drive's 0x6076,
        else the config's."""
        rated = rated_torque if rated_torque is not None else d.rated_torque
        if rated is None:
            raise ValueError(f"drive {d.joint}: no rated torque (read 0x6076 or give rated_torque)")
        return cls(d.gear_ratio * d.encoder_counts / (2.0 * math.pi), rated, d.max_torque, d.polarity,
                   d.position_offset, velocity_factor(d))

    @property
    def max_torque_permille(self) -> int:
        return int(round(1000.0 * self.max_torque / self.rated_torque))

    # -- position -------------------------------------------------------------------------
    def counts(self, angle: float) -> int:
        """Joint angle (rad) -> position in counts (nearest count, within INTEGER32)."""
        return _int32(self.polarity * (angle - self.position_offset) * self.counts_per_rad)

    def angle(self, counts: int) -> float:
        return self.polarity * counts / self.counts_per_rad + self.position_offset

    def angle_delta(self, counts: float) -> float:
        """A position difference (counts) as a joint angle difference (rad)."""
        return self.polarity * counts / self.counts_per_rad

    def count_rate(self, counts_per_s: float) -> float:
        """A rate in counts/s (a drive's interpolator) as a joint rate (rad/s)."""
        return self.polarity * counts_per_s / self.counts_per_rad

    def counts_span(self, lo: float, hi: float) -> tuple[int, int]:
        """A joint range (rad) as (min, max) counts, ordered whatever the polarity."""
        a, b = self.counts(lo), self.counts(hi)
        return min(a, b), max(a, b)

    # -- velocity and acceleration -----------------------------------------------------
    def velocity(self, rate: float) -> int:
        """Joint rate (rad/s) -> the drive's velocity unit (nearest, within INTEGER32)."""
        return _int32(self.polarity * rate * self.counts_per_rad * self.velocity_per_count_s)

    def rate(self, velocity: int) -> float:
        return self.polarity * velocity / (self.counts_per_rad * self.velocity_per_count_s)

    def speed(self, rate: float) -> int:
        """A joint speed (rad/s, a magnitude: 0x6080, 0x6099) in the drive's velocity unit."""
        return abs(self.velocity(abs(rate)))

    def acceleration(self, accel: float) -> int:
        """A joint acceleration magnitude (rad/s²) in velocity units per second (0x6085, 0x609A)."""
        return abs(self.velocity(abs(accel)))

    # -- torque ---------------------------------------------------------------------------
    def permille(self, torque: float) -> int:
        """Joint torque (N m) -> per-mille of rated, clipped to the max torque."""
        lim = self.max_torque_permille
        return max(-lim, min(lim, int(round(self.polarity * 1000.0 * torque / self.rated_torque))))

    def torque(self, permille: int) -> float:
        return self.polarity * permille * self.rated_torque / 1000.0


def velocity_factor(d: DriveConfig) -> float:
    """Drive velocity units per motor count/s for the drive's `velocity_unit`."""
    u = d.velocity_unit
    if not isinstance(u, str):
        return float(u)
    if u == "counts/s":
        return 1.0
    return 60.0 / d.encoder_counts / _RPM_PER_UNIT[u]  # counts/s -> rev/min -> unit


def velocity_unit_code(d: DriveConfig) -> int | None:
    """The 0x60A9 value the drive must report for the configured unit (None: a bare factor)."""
    return VELOCITY_UNIT_CODES.get(d.velocity_unit) if isinstance(d.velocity_unit, str) else None


def joint_rated_torque(motor_rated_mNm: int, d: DriveConfig) -> float:
    """N m at the joint of a motor rated torque 0x6076 (mN m at the motor)."""
    k = d.torque_constant if d.torque_constant is not None else d.gear_ratio
    return motor_rated_mNm * k / 1000.0


def motor_rated_mNm(d: DriveConfig) -> int:
    """The 0x6076 (mN m at the motor) of a drive whose joint rated torque is configured."""
    if d.rated_torque is None:
        raise ValueError(f"drive {d.joint}: rated_torque is not configured")
    k = d.torque_constant if d.torque_constant is not None else d.gear_ratio
    return int(round(1000.0 * d.rated_torque / k))


def _int32(x: float) -> int:
    return int(round(min(max(x, -2.0**31), 2.0**31 - 1)))
