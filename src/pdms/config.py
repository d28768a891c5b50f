"""Constants and configuration of the PDM score (NAVSIM v1.1 defaults).

The numbers here:

* :data:`PACIFICA` — the ego vehicle (nuPlan's Chrysler Pacifica); not configurable, as in NAVSIM.
  :data:`CANDIDATE_SAMPLING` (8 poses at 0.5 s: what an agent outputs) and :data:`SCORING_SAMPLING` (40 steps
  of 0.1 s) — the two trajectory samplings. The state layout and SE(2) maths are in :mod:`pdms.se2`.
* :class:`TrackerConfig` / :class:`BicycleConfig` — the LQR tracker and kinematic bicycle model that
  turn a proposal into simulated states.
* :class:`PDMSConfig` — metric thresholds and aggregation weights (v1.1). An RL reward may, for instance, use
  ``PDMSConfig(progress_weight=10.0)``.
* :class:`EPDMSConfig` — the same for NAVSIM v2.2's extended score (EPDMS), with
  :class:`ExtendedComfortBounds`.

All defaults reproduce NAVSIM v1.1 (``PDMScorerConfig``, ``BatchLQRTracker``,
``BatchKinematicBicycleModel``, ``pdm_comfort_metrics``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, is_dataclass

import numpy as np


@dataclass(frozen=True)
class VehicleParameters:
    """Ego footprint, measured from the rear-axle centre."""

    width: float = 1.1485 * 2.0  # [m]
    front_length: float = 4.049  # [m] rear axle -> front bumper
    rear_length: float = 1.127  # [m] rear axle -> rear bumper
    wheel_base: float = 3.089  # [m]
    height: float = 1.777  # [m] (unused by the score)

    @property
    def length(self) -> float:  # [m]
        return self.front_length + self.rear_length

    @property
    def half_length(self) -> float:  # [m]
        return self.length / 2.0

    @property
    def half_width(self) -> float:  # [m]
        return self.width / 2.0

    @property
    def rear_axle_to_center(self) -> float:  # [m] along the heading
        return self.half_length - self.rear_length


PACIFICA = VehicleParameters()


@dataclass(frozen=True)
class TrajectorySampling:
    """``num_poses`` poses after t0, ``interval_s`` apart (nuPlan ``TrajectorySampling``); pose k at ``k * interval_s``,
    k = 1 ... num_poses."""

    num_poses: int
    interval_s: float  # [s]

    @property
    def time_horizon_s(self) -> float:  # [s]
        return self.num_poses * self.interval_s


CANDIDATE_SAMPLING = TrajectorySampling(num_poses=8, interval_s=0.5)  # an agent's trajectory: t = 0.5 ... 4.0 s
SCORING_SAMPLING = TrajectorySampling(num_poses=40, interval_s=0.1)  # simulation and scoring (NAVSIM v1.1 / v2.2)


@dataclass(frozen=True)
class TrackerConfig:
    """Batched LQR tracker (NAVSIM ``BatchLQRTracker`` defaults)."""

    q_longitudinal: float = 10.0  # weight on the velocity error
    r_longitudinal: float = 1.0  # weight on the acceleration input
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)  # lateral error, heading error, steering angle
    r_lateral: float = 1.0  # weight on the steering-rate input
    discretization_time: float = 0.1  # [s]
    tracking_horizon: int = 10  # [steps] LQR look-ahead
    jerk_penalty: float = 1e-4  # velocity-profile fit regulariser
    curvature_rate_penalty: float = 1e-2  # curvature-profile fit regulariser
    initial_curvature_penalty: float = 1e-10  # keeps the curvature fit regular at zero speed
    stopping_proportional_gain: float = 0.5  # [1/s]
    stopping_velocity: float = 0.2  # [m/s] below this (reference and ego) the P stopping controller acts


@dataclass(frozen=True)
class BicycleConfig:
    """Kinematic bicycle model with first-order actuator delays (NAVSIM ``BatchKinematicBicycleModel``)."""

    max_steering_angle: float = np.pi / 3  # [rad]
    accel_time_constant: float = 0.2  # [s]
    steering_angle_time_constant: float = 0.05  # [s]


@dataclass(frozen=True)
class ComfortBounds:
    """Comfort thresholds (nuPlan / NAVSIM v1.1 ``pdm_comfort_metrics``); all bounds are strict."""

    min_lon_accel: float = -4.05  # [m/s^2]
    max_lon_accel: float = 2.40  # [m/s^2]
    max_abs_lat_accel: float = 4.89  # [m/s^2]
    max_abs_mag_jerk: float = 8.37  # [m/s^3]
    max_abs_lon_jerk: float = 4.13  # [m/s^3]
    max_abs_yaw_accel: float = 1.93  # [rad/s^2]
    max_abs_yaw_rate: float = 0.95  # [rad/s]


@dataclass(frozen=True)
class PDMSConfig:
    """Metric thresholds and aggregation weights of the PDM score (v1.1 defaults)."""

    # weights of the weighted average (their sum is the denominator; a zero weight still counts 0)
    progress_weight: float = 5.0
    ttc_weight: float = 5.0
    comfort_weight: float = 2.0
    driving_direction_weight: float = 0.0

    # driving-direction compliance
    driving_direction_horizon: float = 1.0  # [s] window of the summed oncoming progress
    driving_direction_compliance_threshold: float = 2.0  # [m] below: 1.0
    driving_direction_violation_threshold: float = 6.0  # [m] below: 0.5, else 0.0

    # collisions and time to collision
    collision_stopped_speed_threshold: float = 5e-2  # [m/s] ego / track "stopped" for NC classification
    stopped_speed_threshold: float = 5e-3  # [m/s] ego slower than this is skipped by TTC
    static_collision_score: float = 0.5  # NC for an at-fault collision with a non-agent object
    ttc_future_steps: tuple[int, ...] = (0, 3, 6, 9)  # [steps of 0.1 s] ego box projections for TTC
    ahead_angle_deg: float = 30.0  # [deg] object "ahead" of the ego
    behind_angle_deg: float = 150.0  # [deg] object "behind" the ego

    # progress
    progress_distance_threshold: float = 5.0  # [m] below (max masked raw progress): EP = 1 (or 0)

    comfort: ComfortBounds = ComfortBounds()

    # simulation
    num_poses: int = SCORING_SAMPLING.num_poses  # simulated steps after t0 (40)
    interval_s: float = SCORING_SAMPLING.interval_s  # [s] simulation / scoring step (0.1)
    tracker: TrackerConfig = TrackerConfig()
    bicycle: BicycleConfig = BicycleConfig()

    def __post_init__(self) -> None:
        _check_finite(self, "PDMSConfig")
        weights = (self.progress_weight, self.ttc_weight, self.comfort_weight, self.driving_direction_weight)
        if any(w < 0 for w in weights) or sum(weights) <= 0:
            raise ValueError(f"PDMSConfig: weights must be >= 0 with a positive sum, got {weights}")
        if self.num_poses != SCORING_SAMPLING.num_poses or abs(self.interval_s - SCORING_SAMPLING.interval_s) > 1e-12:
            raise ValueError("PDMSConfig: only the v1.1 sampling (40 steps of 0.1 s) is supported")
        horizon_s = self.num_poses * self.interval_s
        ranges = {  # field -> (low, high), both inclusive
            "driving_direction_horizon": (0.0, horizon_s),
            "driving_direction_compliance_threshold": (0.0, math.inf),
            "driving_direction_violation_threshold": (self.driving_direction_compliance_threshold, math.inf),
            "collision_stopped_speed_threshold": (0.0, math.inf),
            "stopped_speed_threshold": (0.0, math.inf),
            "static_collision_score": (0.0, 1.0),
            "ahead_angle_deg": (0.0, 180.0),
            "behind_angle_deg": (0.0, 180.0),
            "progress_distance_threshold": (0.0, math.inf),
        }
        for name, (low, high) in ranges.items():
            value = getattr(self, name)
            if not low <= value <= high:
                raise ValueError(f"PDMSConfig: {name} must lie in [{low:g}, {high:g}], got {value!r}")
        steps = self.ttc_future_steps
        if not steps or any(isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k <= self.num_poses
                            for k in steps):
            raise ValueError(f"PDMSConfig: ttc_future_steps must be integers in [0, {self.num_poses}], got {steps!r}")

    @property
    def weights(self) -> np.ndarray:
        """(4,) weights in NAVSIM's order: progress, TTC, comfort, driving direction."""
        return np.array(
            [self.progress_weight, self.ttc_weight, self.comfort_weight, self.driving_direction_weight],
            dtype=np.float64,
        )


def _check_finite(config: object, where: str) -> None:
    """Every float of a (nested) config dataclass must be finite: a NaN or Inf would only show up as NaN
    scores, or as every comparison silently false."""
    for f in fields(config):
        value = getattr(config, f.name)
        if is_dataclass(value):
            _check_finite(value, f"{where}.{f.name}")
            continue
        for item in value if isinstance(value, tuple) else (value,):
            if isinstance(item, (float, np.floating)) and not math.isfinite(item):
                raise ValueError(f"{where}: {f.name} must be finite, got {value!r}")


AGENT_TYPES = frozenset({"vehicle", "pedestrian", "bicycle"})  # collision -> NC 0
STATIC_TYPES = frozenset({"traffic_cone", "barrier", "czone_sign", "generic_object"})  # collision -> NC 0.5
OBJECT_TYPES = AGENT_TYPES | STATIC_TYPES

DRIVABLE_TYPES = frozenset({"ROADBLOCK", "INTERSECTION", "DRIVABLE_AREA", "CARPARK_AREA"})
LANE_TYPES = frozenset({"LANE", "LANE_CONNECTOR"})
RED_LIGHT_MARKER = "red_light"  # NAVSIM skips every observation token containing this substring


@dataclass(frozen=True)
class ExtendedComfortBounds:
    """Two-frame extended comfort (NAVSIM v2.2 ``ego_is_two_frame_extended_comfort``): RMS of the difference
    between two consecutive plans' filtered signals, each bound inclusive."""

    max_rms_acceleration: float = 0.7  # [m/s^2]
    max_rms_jerk: float = 0.5  # [m/s^3]
    max_rms_yaw_rate: float = 0.1  # [rad/s]
    max_rms_yaw_accel: float = 0.1  # [rad/s^2]


@dataclass(frozen=True)
class EPDMSConfig:
    """The extended PDM score of NAVSIM v2.2 (``PDMScorerConfig`` of v2.2, one-stage aggregation).

    Multipliers NC, DAC, DDC, TLC; weighted average of EP, TTC, LK, HC and EC with the weights below (EC's
    weight is dropped for a token without a predecessor). Field names shared with :class:`PDMSConfig` mean
    the same and have the same defaults.
    """

    # weights of the weighted average
    progress_weight: float = 5.0
    ttc_weight: float = 5.0
    lane_keeping_weight: float = 2.0
    history_comfort_weight: float = 2.0
    two_frame_extended_comfort_weight: float = 2.0

    # driving-direction compliance (a multiplier in v2; steps with the box centre in an intersection count 0)
    driving_direction_horizon: float = 1.0  # [s]
    driving_direction_compliance_threshold: float = 2.0  # [m]
    driving_direction_violation_threshold: float = 6.0  # [m]

    # collisions and time to collision (as v1.1; TTC only for steps 0 ... 40 - max(ttc_future_steps))
    collision_stopped_speed_threshold: float = 5e-2  # [m/s]
    stopped_speed_threshold: float = 5e-3  # [m/s]
    static_collision_score: float = 0.5
    ttc_future_steps: tuple[int, ...] = (0, 3, 6, 9)  # [steps of 0.1 s] (future_collision_horizon_window 1 s)
    ahead_angle_deg: float = 30.0  # [deg]
    behind_angle_deg: float = 150.0  # [deg]

    # progress: EP = clip(raw / M, 0, 1) with M = max(raw * multipliers) if M > threshold, else 1
    progress_distance_threshold: float = 5.0  # [m]

    # lane keeping
    lane_keeping_deviation_limit: float = 0.5  # [m] box centre to route centerline
    lane_keeping_horizon_window: float = 2.0  # [s] consecutive time above the limit that fails LK

    # human-penalty filter: a metric the logged human scores exactly 0 on is set to 1 for the candidate
    human_penalty_filter: bool = True

    comfort: ComfortBounds = ComfortBounds()  # history comfort (v2.2 filters, see pdms.metrics.comfort)
    extended_comfort: ExtendedComfortBounds = ExtendedComfortBounds()
    extended_comfort_max_gap_s: float = 0.55  # [s] tokens of one log this close in start time are paired

    # simulation
    num_poses: int = SCORING_SAMPLING.num_poses  # 40
    interval_s: float = SCORING_SAMPLING.interval_s  # [s] 0.1
    tracker: TrackerConfig = TrackerConfig()
    bicycle: BicycleConfig = BicycleConfig()

    def __post_init__(self) -> None:
        weights = (self.progress_weight, self.ttc_weight, self.lane_keeping_weight, self.history_comfort_weight,
                   self.two_frame_extended_comfort_weight)
        if any(w < 0 for w in weights) or sum(weights[:4]) <= 0:
            raise ValueError(f"EPDMSConfig: weights must be >= 0 with a positive sum without EC, got {weights}")
        if self.num_poses != SCORING_SAMPLING.num_poses or abs(self.interval_s - SCORING_SAMPLING.interval_s) > 1e-12:
            raise ValueError("EPDMSConfig: only the v2.2 sampling (40 steps of 0.1 s) is supported")

    @property
    def weights(self) -> np.ndarray:
        """(5,) weights in NAVSIM's ``WeightedMetricIndex`` order: EP, TTC, LK, HC, EC."""
        return np.array([self.progress_weight, self.ttc_weight, self.lane_keeping_weight,
                         self.history_comfort_weight, self.two_frame_extended_comfort_weight], dtype=np.float64)
