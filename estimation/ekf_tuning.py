"""The mission EKF's noise levels and supervision thresholds."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class EkfTuning:
    """Noise levels and supervision thresholds (SI). Defaults suit the default testbed."""

    joint_torque_psd: float = 2.0e-8  # N² m² s: friction and torque-resolution error per joint
    base_force_psd: float = 4.0e-6  # N² s: air-film drag and other unmodelled base forces
    base_torque_psd: float = 1.0e-7  # N² m² s
    thrust_scatter: float = 0.10  # relative force error of a valve (mock ±10 %)
    thrust_correlation: float = 0.1  # s: a valve's force error lasts a PWM period at least
    model_uncertainty: float = 0.10  # relative error of the model's masses and inertias (±10 %)
    model_correlation: float = 0.5  # s
    disturbance_rw: float = 1.0e-9  # (m/s²)²/s random walk of d (drag varies with speed)
    # Free object: drag and tilt, and also the persistent error of its two markers (pixel
    # locking: 0.03 mm, 0.01° for seconds on a still rod). With less, 60 Hz views of a still
    # rod average that error down and the rod's NEES was 4-13 for seconds.
    object_accel_psd: float = 1.0e-9  # (m/s²)² s
    object_alpha_psd: float = 3.0e-8  # (rad/s²)² s
    # While the jaws are around the rod the rod can be nudged by a gripper before the grasp
    # closes: the free-object noise for that time (0.5 mm, 0.1° in 2 s of coasting).
    object_contact_accel_psd: float = 1.0e-7  # (m/s²)² s
    object_contact_alpha_psd: float = 1.0e-6  # (rad/s²)² s
    gyro_bias_tau: float = 100.0  # s, correlation time of the bias instability
    joint_velocity_sigma: float = 2.0e-5  # rad/s, drive velocity (beyond quantization)
    # Compliance of the grasp (object observations while attached): the rod settles in the
    # jaws after the offset is frozen, and the grippers over the rod's ends pull its markers'
    # edges (0.2-0.7 mm on the mock); the base's own markers keep the composite's pose.
    grasp_sigma: float = 1.0e-3  # m
    grasp_angle_sigma: float = math.radians(0.2)  # rad
    # An arm beside a rod marker before the grasp (set_object_contact) pulls its corner
    # refinement: 0.25-0.45 mm on the mock with both rod markers, up to 1 mm with one. Its
    # views are kept with this floor at the markers seen (n markers: / √n) rather than
    # dropped: the final approach creeps for up to 10 s, and a rod coasting that long on its
    # air bearing drifted 2-2.5 mm from its velocity error alone (4 mm at the grasp in the
    # worst Monte Carlo run). The floor takes the shape of the view's own covariance (see
    # `edge_floor`): a view from one 60 mm marker has its heading from that marker's corners
    # alone, and a 1 mm pull of one edge turns it by 0.5°, 2 mm at the far gripping point
    # (enough to abort an approach 1.5 mm from contact).
    arm_edge_sigma: float = 7.0e-4  # m
    # Vision error floor, added to every pose observation's covariance (per axis, for a pose
    # from ONE marker; n markers: / √n). The pipeline's covariance is its per-frame noise,
    # but a marker's corners also carry errors that persist from frame to frame: the
    # sub-pixel bias of a marker sliding across the pixel grid (pixel locking, ~0.05-0.1 mm
    # at 30 mm/s on the default camera) and, near the grasp, an arm's edge beside a marker
    # pulling its corner refinement (0.3 mm with 2 rod markers, up to 1 mm with 1). Fused
    # at 60 Hz as white noise they made the filter overconfident: in closed loop its gate
    # rejected good frames once the base moved and most rod frames in the approach.
    # The attitude floor: with the base at some poses (case1) the four base markers' pose
    # is off by 0.013° RMS for seconds (5σ of the pipeline's own covariance); the gyro
    # carries the attitude between frames, so a loose floor costs little.
    vision_marker_floor: float = 2.5e-4  # m
    vision_angle_floor: float = math.radians(0.03)  # rad
    friction_rate: float = 0.01  # rad/s, smoothing of the Coulomb friction sign
    stiction_time: float = 0.02  # s: near zero speed the friction is unknown for about this long
    max_step: float = 0.005  # s, longest single propagation step
    history: float = 0.5  # s of state history for late measurements
    # s between history records: a late measurement is fused at the nearest one, its offset
    # (≤ half this) extrapolated with the velocities (accelerations of ~0.03 m/s² make that
    # < 1e-6 m); fewer records, fewer products per late correction.
    record_period: float = 0.0079
    max_gap: float = 1.0  # s: a measurement stamped further ahead of the estimate is dropped
    # s: a measurement this close to now is fused now (extrapolated by the velocities),
    # older ones at their time in the history. The gyro rate changes < 1e-4 rad/s in 5 ms.
    direct_tolerance: tuple[tuple[str, float], ...] = (
        ("joints", 5e-4), ("gyro", 5e-3), ("vision_base", 5e-4), ("vision_object", 5e-4))
    gate_probability: float = 0.9995  # χ² gate
    max_consecutive_rejects: tuple[tuple[str, int], ...] = (
        ("joints", 25), ("gyro", 40), ("vision_base", 12), ("vision_object", 12))
    nis_alpha: float = 0.02  # EWMA weight of the recent NIS
    nis_limit: float = 3.0  # recent NIS / dof above this (after nis_min_samples) diverges
    nis_min_samples: int = 100
    max_position_std: float = 0.02  # m, base position std beyond this is a blow-up
    max_attitude_std: float = math.radians(3.0)
    init_max_position_std: float = 0.002  # m, a fix this uncertain does not initialize
    init_max_angle_std: float = math.radians(0.5)
    init_window: float = 0.25  # s, two fixes this close in time make a consistent pair
    init_joint_age: float = 0.1  # s
    init_joint_accel: float = 5.0  # rad/s², bound used to age a joint sample to the fix time
    init_dist_sigma: float = 3.0e-4  # m/s², prior on d
