"""What a real air-bearing table differs in from the ideal model (docs/architecture.md §4), seeded.

`Imperfections.none()` switches every one of them off: the mock is then the
project's `DualArmModel` exactly (tests/unit/test_model_vs_mujoco.py checks that).
`Imperfections.default(seed)` draws docs/architecture.md §4's magnitudes from one seed, so a
seed gives one table, bit for bit:

| imperfection | draw |
| --- | --- |
| table tilt | sin(tilt) = 5e-6 · U(0.2, 1), direction U(-π, π]: a table levelled to ~5 µrad |
|  | (DESIGN's ≤ 1e-4 g is the bound; a scenario's `tilt_g` sets any value up to it) |
| air-film drag | linear viscous, each × U(0.5, 1.5): base 0.03 N s/m, 0.002 N m s/rad; |
|  | object 0.01 N s/m, 1e-4 N m s/rad |
| centroid offset | each component U(-5, 5) mm, in C_B |
| thruster force | per valve × (1 + U(-0.1, 0.1)) |
| valve delays | per valve, open and close delay × (1 + U(-0.25, 0.25)) |
| joint friction | Coulomb, the drives' `friction` of the config |
| gas mass | the base loses the mass of the gas it expels |

The drag acts as damping on the planar joints (through O for the base, through
the rod centre for the object). Why these numbers: an air film of viscosity
1.8e-5 Pa s, ~10 µm thick, under ~0.015 m² of pads shears at μA/h ≈ 0.03 N s/m;
the angular value is that times the pads' squared radius (~0.07 m²). Time
constants are minutes, as on a real table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from testbed.config import JOINT_NAMES, TestbedConfig, default_config

# A salt so the imperfection draws are independent of other consumers of `seed`
# (sensor noise, scenario draws) that also seed from the run's seed.
_STREAM = 0x1A1B_7E57
DRAG_BASE = (0.03, 0.002)  # N s/m, N m s/rad
DRAG_OBJECT = (0.01, 1e-4)
MAX_TILT = 1e-4  # sin(tilt): in-plane gravity ≤ 1e-4 g (docs/architecture.md §4 bound)
# Default draws: a well-levelled table. At the bound the free rod would slide
# ½·1e-3 m/s²·t², metres over a mission, off any 4 × 3 m table.
DEFAULT_TILT = 5e-6
MAX_CENTROID_OFFSET = 0.005  # m
THRUST_SCATTER = 0.10
DELAY_SCATTER = 0.25


# Tuple fields whose length is fixed (the per-valve ones follow the config).
_FIXED_LENGTH = ("drag_base", "drag_object", "centroid_offset", "joint_friction")


def _check_names(where: str, names) -> None:
    known = Imperfections.__dataclass_fields__
    unknown = sorted(set(names) - set(known))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; known: {', '.join(known)}")


@dataclass(frozen=True)
class Imperfections:
    """One table's deviations from the ideal model. Empty per-valve tuples mean "none"."""

    tilt: float = 0.0  # rad; in-plane gravity is g sin(tilt)
    tilt_direction: float = 0.0  # rad, table-frame direction the table slopes down to
    drag_base: tuple[float, float] = (0.0, 0.0)  # N s/m on (X0, Y0), N m s/rad on θ0
    drag_object: tuple[float, float] = (0.0, 0.0)
    centroid_offset: tuple[float, float] = (0.0, 0.0)  # m, added to cfg.robot.centroid (C_B)
    thrust_scale: tuple[float, ...] = ()  # per valve force multiplier
    open_delay_scale: tuple[float, ...] = ()  # per valve multiplier of thrusters.open_delay
    close_delay_scale: tuple[float, ...] = ()
    joint_friction: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # N m, q order
    gas_mass: bool = False  # base mass drops by the gas used

    @classmethod
    def none(cls) -> Imperfections:
        """The ideal table: the mock is exactly `DualArmModel`."""
        return cls()

    @classmethod
    def default(cls, seed: int, cfg: TestbedConfig | None = None) -> Imperfections:
        """docs/architecture.md §4's magnitudes, drawn from `seed` (same seed, same table)."""
        cfg = cfg or default_config()
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), _STREAM]))
        n = len(cfg.thrusters.valve)
        # Fixed draw order: adding a field at the end keeps earlier draws unchanged.
        tilt = math.asin(DEFAULT_TILT * rng.uniform(0.2, 1.0))
        tilt_dir = float(rng.uniform(-math.pi, math.pi))
        db = tuple(float(v * rng.uniform(0.5, 1.5)) for v in DRAG_BASE)
        do = tuple(float(v * rng.uniform(0.5, 1.5)) for v in DRAG_OBJECT)
        off = tuple(float(v) for v in rng.uniform(-MAX_CENTROID_OFFSET, MAX_CENTROID_OFFSET, 2))
        thrust = tuple(float(v) for v in 1.0 + rng.uniform(-THRUST_SCATTER, THRUST_SCATTER, n))
        od = tuple(float(v) for v in 1.0 + rng.uniform(-DELAY_SCATTER, DELAY_SCATTER, n))
        cd = tuple(float(v) for v in 1.0 + rng.uniform(-DELAY_SCATTER, DELAY_SCATTER, n))
        fr = tuple(float(cfg.drive_for(j).friction) for j in JOINT_NAMES)
        return cls(tilt=tilt, tilt_direction=tilt_dir, drag_base=db, drag_object=do,
                   centroid_offset=off, thrust_scale=thrust, open_delay_scale=od,
                   close_delay_scale=cd, joint_friction=fr, gas_mass=True)

    def only(self, *names: str) -> Imperfections:
        """A copy keeping just the named imperfections (tests isolate one effect)."""
        _check_names("Imperfections.only", names)
        return replace(Imperfections.none(), **{k: getattr(self, k) for k in names})

    def with_overrides(self, **values) -> Imperfections:
        """A copy with some fields set (a scenario's `[disturbances]` table).

        Keys are the field names; `tilt_g` may stand for `tilt` as the in-plane
        fraction of g (sin tilt). Lists become tuples; a bad key or value is a
        ValueError naming it.
        """
        values = dict(values)
        if "tilt_g" in values:
            g = values.pop("tilt_g")
            if not isinstance(g, int | float) or not 0.0 <= g < 1.0:
                raise ValueError(f"disturbances.tilt_g: must be a number in [0, 1), got {g!r}")
            values["tilt"] = math.asin(g)
        _check_names("disturbances", values)
        out = {}
        for k, v in values.items():
            cur = getattr(self, k)
            try:
                if isinstance(cur, bool):
                    if not isinstance(v, bool):
                        raise TypeError
                    out[k] = v
                elif isinstance(cur, tuple):
                    out[k] = tuple(float(x) for x in v)
                    if k in _FIXED_LENGTH and len(out[k]) != len(cur):
                        raise TypeError
                else:
                    out[k] = float(v)
            except (TypeError, ValueError):
                kind = ("true/false" if isinstance(cur, bool) else
                        f"a list of {len(cur)} numbers" if k in _FIXED_LENGTH else
                        "a list of numbers" if isinstance(cur, tuple) else "a number")
                raise ValueError(f"disturbances.{k}: must be {kind}, got {v!r}") from None
        return replace(self, **out)

    # Per-valve accessors: an empty tuple means "no scatter".
    def thrust_of(self, i: int) -> float:
        return self.thrust_scale[i] if self.thrust_scale else 1.0

    def open_delay_of(self, i: int) -> float:
        return self.open_delay_scale[i] if self.open_delay_scale else 1.0

    def close_delay_of(self, i: int) -> float:
        return self.close_delay_scale[i] if self.close_delay_scale else 1.0

    def gravity(self, g: float) -> tuple[float, float]:
        """In-plane gravity (table frame) of the tilted table; the planar joints remove z."""
        a = g * math.sin(self.tilt)
        return a * math.cos(self.tilt_direction), a * math.sin(self.tilt_direction)
