"""A PNG report of a recorded run (`testbed report RUN.mcap`).

Left: the table seen from above, to scale: the base centroid's path (the estimate on
`state`; for mock runs also the truth on `truth`, dashed), the robot drawn at a few
instants, the rod where it started, where it is at the end, and its target pose. Right,
on one time axis: Δp of each end-effector, Δn, base speed, clearance (`control/errors`)
and gas used, with the mission phases (`control/phase` changes) as coloured bands and
the step changes as dotted lines.

Drawn with matplotlib's Agg canvas (no pyplot: no global backend, no display). A
recording cut short (the writer was killed) is reported up to where it ends and the
report says so; any other damage is an error naming the byte offset (RecordingError).
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Polygon as PolygonPatch
from matplotlib.patches import Rectangle

from testbed.config import ConfigError, TestbedConfig, default_config, parse_config
from testbed.model.geometry import RobotGeometry
from testbed.recording.mcap_file import Damage, RecordingError, read_recording

STATE, TRUTH, ERRORS, PHASE, EVENTS = "state", "truth", "control/errors", "control/phase", "events"
READ_TOPICS = (STATE, TRUTH, ERRORS, PHASE, EVENTS)
# control/errors series plotted, each with its axis label and the factor to display units
ERROR_PANELS: tuple[tuple[tuple[str, ...], str, float], ...] = (
    (("dp1_m", "dp2_m"), "Δp end-effectors [mm]", 1e3),
    (("dn_rad",), "Δn [deg]", 180.0 / math.pi),
    (("base_speed_mps",), "base speed [mm/s]", 1e3),
    (("clearance_m",), "clearance [mm]", 1e3),
    (("gas_Ns",), "gas used [N s]", 1.0),
)
SERIES = tuple(k for keys, _, _ in ERROR_PANELS for k in keys)
PHASE_COLOURS = {"init": "#bdbdbd", "alignment": "#9ecae1", "acquisition": "#fdae6b", "task": "#a1d99b",
                 "hold": "#ffe082", "abort": "#ef9a9a", "done": "#c5b0d5"}
SNAPSHOTS = 4  # instants the robot is drawn at
FIGSIZE = (14.0, 9.0)  # in
DPI = 100  # → 1400 × 900 px
# problems read_recording reports when a file simply ends early (the writer was killed)
_TRUNCATED = ("file ends without a footer", "truncated ")


class ReportError(Exception):
    """A recording that holds nothing to report, or a report that cannot be written."""


@dataclass
class ReportSummary:
    out: Path
    size_px: tuple[int, int]  # width, height
    samples: dict[str, int]  # messages read per topic (state, truth, control/errors, ...)
    points: dict[str, int]  # finite samples per plotted control/errors series
    phases: list[str]  # distinct phases, in the order they began
    phase_changes: list[tuple[float, str, str]]  # (t, phase, step) of every control/phase message
    t_end: float  # s, last time seen
    truncated: Damage | None = None  # where a cut-short recording ends
    notes: list[str] = field(default_factory=list)


@dataclass
class _Run:
    t_state: list[float] = field(default_factory=list)
    q_state: list[list[float]] = field(default_factory=list)
    obj_state: list[list[float]] = field(default_factory=list)
    t_truth: list[float] = field(default_factory=list)
    q_truth: list[list[float]] = field(default_factory=list)
    t_err: list[float] = field(default_factory=list)
    errors: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in SERIES})
    phases: list[tuple[float, str, str]] = field(default_factory=list)
    events: list[tuple[float, str, str]] = field(default_factory=list)
    samples: dict[str, int] = field(default_factory=lambda: dict.fromkeys(READ_TOPICS, 0))


def _num(v) -> float:
    return math.nan if v is None else float(v)


def _read(rec) -> _Run:
    run = _Run()
    for m in rec.messages(READ_TOPICS):
        d = m.data
        run.samples[m.topic] += 1
        if m.topic == STATE:
            run.t_state.append(m.t)
            run.q_state.append([_num(v) for v in d["q"]])
            run.obj_state.append([_num(v) for v in d["object_pose"]])
        elif m.topic == TRUTH:
            run.t_truth.append(m.t)
            run.q_truth.append([_num(v) for v in d["q"]])
        elif m.topic == ERRORS:
            run.t_err.append(m.t)
            e = d["errors"]
            for k in SERIES:
                run.errors[k].append(_num(e.get(k)))
        elif m.topic == PHASE:
            run.phases.append((m.t, str(d["phase"]), str(d.get("step", ""))))
        else:
            run.events.append((m.t, str(d.get("kind", "")), str(d.get("reason", ""))))
    return run


def _config(run_meta: dict, notes: list[str]) -> TestbedConfig:
    text = run_meta.get("config_toml")
    if text is None:
        notes.append("no run config in the recording: drawn with the default testbed")
        return default_config()
    try:
        return parse_config(tomllib.loads(text), source="run metadata config_toml")
    except (tomllib.TOMLDecodeError, ConfigError) as e:
        notes.append(f"run config unreadable ({type(e).__name__}): drawn with the default testbed")
        return default_config()


def _scenario_poses(run_meta: dict) -> tuple[list[float] | None, list[float] | None]:
    """Rod start and target poses from the run's scenario, if recorded."""
    try:
        sc = json.loads(run_meta["scenario_json"])
        return [float(x) for x in sc["object"]["pose"]], [float(x) for x in sc["target"]["pose"]]
    except (KeyError, ValueError, TypeError):
        return None, None


def _result(metadata: dict) -> dict:
    try:
        return json.loads(metadata["result"]["json"])
    except (KeyError, ValueError, TypeError):
        return {}


def make_report(path: str | Path, out: str | Path | None = None) -> ReportSummary:
    """Write the PNG report of the run recorded at `path` (default: beside it, .png).

    RecordingError (naming the byte offset) for a file that is not an MCAP or is damaged
    other than by ending early; ReportError if it holds no `state` or cannot be written.
    """
    path = Path(path)
    out = Path(out) if out is not None else path.with_suffix(".png")
    rec = read_recording(path, tolerant=True)
    if rec.damage is not None and not rec.damage.problem.startswith(_TRUNCATED):
        raise RecordingError(path, rec.damage.offset, rec.damage.problem)
    run = _read(rec)
    if not run.t_state:
        where = f" before its damage at byte {rec.damage.offset}" if rec.damage else ""
        raise ReportError(f"{path}: no `state` messages{where}: nothing to report")
    notes: list[str] = []
    cfg = _config(rec.run, notes)
    geom = RobotGeometry(cfg)
    times = run.t_state + run.t_truth + run.t_err + [p[0] for p in run.phases]
    t_end = max(times)

    fig = Figure(figsize=FIGSIZE, dpi=DPI, layout="constrained")
    grid = fig.add_gridspec(len(ERROR_PANELS), 2, width_ratios=(1.2, 1.0))
    _draw_map(fig.add_subplot(grid[:, 0]), run, rec.run, cfg, geom)
    axes = [fig.add_subplot(grid[0, 1])]
    axes += [fig.add_subplot(grid[i, 1], sharex=axes[0]) for i in range(1, len(ERROR_PANELS))]
    _draw_series(axes, run, t_end)

    res = _result(rec.metadata)
    title = f"{path.name}: scenario {rec.run.get('scenario', '?')}, seed {rec.run.get('seed', '?')}, " \
            f"{rec.run.get('source', '?')} ({rec.run.get('io', '?')} io), {t_end:.2f} s"
    if res:
        title += f" — {res.get('outcome', '?')}: {res.get('reason', '')}"
    if rec.damage is not None:
        title += f"\nTRUNCATED at byte {rec.damage.offset} ({rec.damage.problem}): reported up to t = {t_end:.2f} s"
    fig.suptitle(title, color="firebrick" if rec.damage else "black", fontsize=11)
    try:
        fig.savefig(out, dpi=DPI, format="png")
    except OSError as e:
        raise ReportError(f"{out}: cannot write: {e.strerror}") from None
    w, h = (round(FIGSIZE[0] * DPI), round(FIGSIZE[1] * DPI))
    phases: list[str] = []
    for _, ph, _ in run.phases:
        if not phases or phases[-1] != ph:
            phases.append(ph)
    points = {k: int(np.isfinite(np.asarray(v, float)).sum()) for k, v in run.errors.items()}
    return ReportSummary(out, (w, h), dict(run.samples), points, phases, list(run.phases), t_end,
                         rec.damage, notes)


# -- drawing ------------------------------------------------------------------------------------
def _rod(ax, geom: RobotGeometry, pose, **style) -> None:
    ax.add_patch(PolygonPatch(geom.object_vertices(np.asarray(pose, float)), closed=True, **style))


def _draw_map(ax, run: _Run, meta: dict, cfg: TestbedConfig, geom: RobotGeometry) -> None:
    sx, sy = cfg.table.size
    k = cfg.table.keep_out
    ax.add_patch(Rectangle((-sx / 2, -sy / 2), sx, sy, facecolor="#f7f7f7", edgecolor="black", lw=1.5,
                           zorder=0, label="table"))
    ax.add_patch(Rectangle((-sx / 2 + k, -sy / 2 + k), sx - 2 * k, sy - 2 * k, fill=False, edgecolor="grey",
                           ls="--", lw=1, zorder=0, label=f"keep-out margin {k:g} m"))
    q = np.asarray(run.q_state, float)
    obj_start, target = _scenario_poses(meta)
    obj_start = obj_start if obj_start is not None else run.obj_state[0]
    extent = [geom.object_vertices(np.asarray(obj_start, float))]

    # the robot at a few instants, fading in with time
    idx = np.unique(np.linspace(0, len(q) - 1, SNAPSHOTS).round().astype(int))
    for n, i in enumerate(idx):
        if not np.isfinite(q[i]).all():
            continue
        a = 0.25 + 0.75 * (n + 1) / len(idx)
        base = geom.base_vertices(q[i])
        extent.append(base)
        ax.add_patch(PolygonPatch(base, closed=True, facecolor="#6baed6", edgecolor="#08519c", alpha=0.35 * a,
                                  lw=1, zorder=2, label="base" if n == len(idx) - 1 else None))
        P = geom.model.joint_points(q[i])
        extent.append(P)
        for j, arm in enumerate((P[0:3], P[3:6])):
            ax.plot(arm[:, 0], arm[:, 1], "-o", color="#08306b", alpha=a, lw=2, ms=3, zorder=3,
                    label="arms" if n == len(idx) - 1 and j == 0 else None)

    # the base centroid's path: estimate, and the truth for mock runs
    cs = np.array([geom.centroid(x) for x in q])
    ax.plot(cs[:, 0], cs[:, 1], color="#2171b5", lw=1.5, zorder=4, label="base centroid (state)")
    if run.q_truth:
        ct = np.array([geom.centroid(x) for x in np.asarray(run.q_truth, float)])
        ax.plot(ct[:, 0], ct[:, 1], color="black", ls="--", lw=1, zorder=4, label="base centroid (truth)")
        extent.append(ct)
    extent.append(cs)

    _rod(ax, geom, obj_start, facecolor="#fd8d3c", edgecolor="#a63603", alpha=0.8, zorder=2, label="rod at start")
    ax.plot(*geom.grip_points(np.asarray(obj_start, float)).T, "x", color="#a63603", zorder=3)
    end = np.asarray(run.obj_state[-1], float)
    if np.isfinite(end).all() and np.hypot(*(end[:2] - np.asarray(obj_start[:2]))) > 1e-3:
        _rod(ax, geom, end, fill=False, edgecolor="#a63603", ls=":", lw=1.5, zorder=2, label="rod at end")
        extent.append(geom.object_vertices(end))
    if target is not None:
        _rod(ax, geom, target, fill=False, edgecolor="#238b45", ls="--", lw=2, zorder=2, label="rod target")
        extent.append(geom.object_vertices(np.asarray(target, float)))

    pts = np.vstack([e for e in extent if np.isfinite(e).all()])
    lo, hi = pts.min(axis=0) - 0.25, pts.max(axis=0) + 0.25
    lo = np.maximum(lo, [-sx / 2 - 0.05, -sy / 2 - 0.05])
    hi = np.minimum(hi, [sx / 2 + 0.05, sy / 2 + 0.05])
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (table)")
    ax.set_ylabel("y [m] (table)")
    ax.set_title("top-down: robot at " + ", ".join(f"{run.t_state[i]:.1f}" for i in idx) + " s (fainter = earlier)")
    ax.grid(True, lw=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3, fontsize=8, frameon=False)


def _bands(ax, phases: list[tuple[float, str, str]], t_end: float, labels: bool) -> None:
    seen: set[str] = set()
    for i, (t, ph, _) in enumerate(phases):
        t1 = phases[i + 1][0] if i + 1 < len(phases) else t_end
        if i > 0 and phases[i - 1][1] == ph:
            ax.axvline(t, color="grey", ls=":", lw=0.8)  # a step change within the phase
        colour = PHASE_COLOURS.get(ph, "#d9d9d9")
        ax.axvspan(t, t1, color=colour, alpha=0.6, lw=0, zorder=0,
                   label=ph if labels and ph not in seen else None)
        seen.add(ph)


def _draw_series(axes, run: _Run, t_end: float) -> None:
    t = np.asarray(run.t_err, float)
    for n, (ax, (keys, label, scale)) in enumerate(zip(axes, ERROR_PANELS, strict=True)):
        _bands(ax, run.phases, t_end, labels=n == 0)
        for k in keys:
            ax.plot(t, np.asarray(run.errors[k], float) * scale, lw=1.2, label=k.rsplit("_", 1)[0]
                    if len(keys) > 1 else None)
        ax.set_ylabel(label, fontsize=9)
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.grid(True, lw=0.3)
        ax.set_xlim(0.0, max(t_end, 1e-3))
        if n < len(axes) - 1:
            ax.tick_params(labelbottom=False)
    for t_ev, kind, reason in run.events:
        if kind in ("safety", "operator", "abort"):
            for ax in axes:
                ax.axvline(t_ev, color="firebrick", lw=1)
            axes[0].annotate(f"{kind}: {reason}", (t_ev, 1), xycoords=("data", "axes fraction"),
                             fontsize=7, color="firebrick", rotation=90, va="top", ha="right")
    axes[0].set_title("errors over time (phases as bands)")
    axes[0].legend(loc="upper right", fontsize=8, ncol=4, framealpha=0.85)
    axes[-1].set_xlabel("t [s] (run clock)")


__all__ = ["ReportError", "ReportSummary", "make_report"]
