"""Kalman filters (filterpy) on the target's bearing and range.

Angles: state [azimuth, azimuth rate, elevation, elevation rate] with a constant-rate model; the
azimuth is unwrapped (it keeps counting past ±pi). Range: state [horizontal range, target speed
away from the vehicle along the line of sight] with a constant-speed target; the vehicle's own
closing speed is a known input, so the vehicle's manoeuvres do not lag through the filter. Both
predict with a variable time step and gate every measurement by its Mahalanobis distance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from control.config import FilterConfig
from control.rotations import wrap_pi

_MIN_COS_EL = 0.05  # azimuth noise grows as 1/cos(elevation); cap it near the nadir


@dataclass(frozen=True)
class UpdateResult:
    """Outcome of one measurement: accepted or gated, with its normalised innovation."""

    accepted: bool
    mahalanobis: float
    reason: str = ""


@dataclass(frozen=True)
class Estimate:
    """Filter state at ``t_s``; range fields are None until a range was measured."""

    t_s: float
    azimuth_rad: float
    azimuth_rate_rad_s: float
    elevation_rad: float
    elevation_rate_rad_s: float
    azimuth_sigma_rad: float
    elevation_sigma_rad: float
    range_m: float | None
    range_rate_m_s: float | None
    target_speed_along_m_s: float | None
    range_sigma_m: float | None


def _cv_matrices(dt: float, accel_var: float) -> tuple[np.ndarray, np.ndarray]:
    f = np.array([[1.0, dt], [0.0, 1.0]])
    q = Q_discrete_white_noise(dim=2, dt=dt, var=accel_var)
    return f, q


class BearingRangeFilter:
    """Azimuth/elevation and range filters sharing one time base ``t_s``."""

    def __init__(self, cfg: FilterConfig) -> None:
        self._cfg = cfg
        self._angles: KalmanFilter | None = None
        self._range: KalmanFilter | None = None
        self.t_s: float | None = None
        self.rejections_in_row = 0
        self._range_rejections = 0

    @property
    def initialized(self) -> bool:
        return self._angles is not None

    @property
    def has_range(self) -> bool:
        return self._range is not None

    @property
    def finite(self) -> bool:
        """Whether every state and covariance entry is finite (False means the filter is broken)."""
        return all(
            bool(np.isfinite(kf.x).all() and np.isfinite(kf.P).all())
            for kf in (self._angles, self._range)
            if kf is not None
        )

    def reset(self) -> None:
        self._angles = None
        self._range = None
        self.t_s = None
        self.rejections_in_row = 0
        self._range_rejections = 0

    def _angle_r(
        self, elevation_rad: float, confidence: float, scale: tuple[float, float] = (1.0, 1.0)
    ) -> np.ndarray:
        sigma = math.radians(self._cfg.angle_sigma_deg) / max(confidence, self._cfg.min_confidence_scale)
        sigma_az = sigma / max(math.cos(elevation_rad), _MIN_COS_EL)
        return np.diag([(sigma_az * scale[0]) ** 2, (sigma * scale[1]) ** 2])

    def start(self, t_s: float, azimuth_rad: float, elevation_rad: float, confidence: float) -> None:
        """(Re)start the angle filter on one measurement; the range filter restarts on its next one."""
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.x = np.array([wrap_pi(azimuth_rad), 0.0, elevation_rad, 0.0])
        r = self._angle_r(elevation_rad, confidence)
        rate_var = math.radians(self._cfg.initial_rate_sigma_deg_s) ** 2
        kf.P = np.diag([r[0, 0], rate_var, r[1, 1], rate_var])
        kf.H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
        kf.R = r
        self._angles = kf
        self._range = None
        self.t_s = t_s
        self.rejections_in_row = 0
        self._range_rejections = 0

    def predict_to(self, t_s: float, closing_speed_m_s: float = 0.0) -> None:
        """Advance both filters to ``t_s`` (no-op for times at or before the filter's);
        ``closing_speed_m_s`` is the vehicle's speed toward the target meanwhile."""
        if self.t_s is None or t_s <= self.t_s:
            return
        dt = t_s - self.t_s
        if self._angles is not None:
            f2, q2 = _cv_matrices(dt, math.radians(self._cfg.angle_accel_sigma_deg_s2) ** 2)
            f = np.zeros((4, 4))
            q = np.zeros((4, 4))
            f[:2, :2] = f[2:, 2:] = f2
            q[:2, :2] = q[2:, 2:] = q2
            self._angles.predict(F=f, Q=q)
        if self._range is not None:
            f2, q2 = _cv_matrices(dt, self._cfg.range_accel_sigma_m_s2**2)
            b = np.array([[-dt], [0.0]])
            self._range.predict(u=np.array([closing_speed_m_s]), B=b, F=f2, Q=q2)
            if self._range.x[0] < 0.0:  # range cannot go negative; keep the prediction physical
                self._range.x[0] = 0.0
        self.t_s = t_s

    def update_angles(
        self,
        t_s: float,
        azimuth_rad: float,
        elevation_rad: float,
        confidence: float,
        closing_speed_m_s: float = 0.0,
        sigma_scale: tuple[float, float] = (1.0, 1.0),
    ) -> UpdateResult:
        """Predict to ``t_s`` and fuse one bearing, unless the innovation gate rejects it;
        ``sigma_scale`` widens the azimuth / elevation noise (a box cut by the image border)."""
        if not (math.isfinite(azimuth_rad) and math.isfinite(elevation_rad)):
            # `nan > gate` is False: a NaN would pass the gate and poison the state for good; it is
            # no evidence against the state either, so it does not count toward a restart
            return UpdateResult(False, math.inf, "bearing not finite")
        if self._angles is None:
            self.start(t_s, azimuth_rad, elevation_rad, confidence)
            return UpdateResult(True, 0.0, "filter started")
        self.predict_to(t_s, closing_speed_m_s)
        kf = self._angles
        r = self._angle_r(elevation_rad, confidence, sigma_scale)
        z = np.array([kf.x[0] + wrap_pi(azimuth_rad - kf.x[0]), elevation_rad])
        y = z - kf.H @ kf.x
        s = kf.H @ kf.P @ kf.H.T + r
        d = math.sqrt(max(float(y @ np.linalg.solve(s, y)), 0.0))
        if not d <= self._cfg.gate_sigma:  # a NaN distance is rejected too
            self.rejections_in_row += 1
            return UpdateResult(False, d, f"bearing gated ({d:.1f} sigma)")
        kf.update(z, R=r)
        self.rejections_in_row = 0
        return UpdateResult(True, d)

    def update_range(
        self, t_s: float, range_m: float, sigma_m: float, closing_speed_m_s: float = 0.0
    ) -> UpdateResult:
        """Fuse one horizontal range measurement (the angle filter must be running)."""
        if self._angles is None:
            return UpdateResult(False, 0.0, "range before bearing")
        if not (math.isfinite(range_m) and math.isfinite(sigma_m)):
            return UpdateResult(False, math.inf, "range not finite")
        self.predict_to(t_s, closing_speed_m_s)
        r = np.array([[max(sigma_m, 1e-3) ** 2]])
        restart = self._range_rejections >= self._cfg.reset_after_rejections
        if self._range is None or restart:
            self._range_rejections = 0
            kf = KalmanFilter(dim_x=2, dim_z=1)
            # a new target is assumed to keep its distance at first (it moves with the vehicle)
            kf.x = np.array([range_m, closing_speed_m_s])
            kf.P = np.diag([r[0, 0], self._cfg.initial_target_speed_sigma_m_s**2])
            kf.H = np.array([[1.0, 0.0]])
            kf.R = r
            self._range = kf
            return UpdateResult(True, 0.0, "range filter restarted" if restart else "range started")
        kf = self._range
        y = range_m - float(kf.x[0])
        s = float((kf.H @ kf.P @ kf.H.T)[0, 0] + r[0, 0])
        d = abs(y) / math.sqrt(s)
        if not d <= self._cfg.gate_sigma:  # a NaN distance is rejected too
            self._range_rejections += 1
            return UpdateResult(False, d, f"range gated ({d:.1f} sigma)")
        self._range_rejections = 0
        kf.update(np.array([range_m]), R=r)
        return UpdateResult(True, d)

    def azimuth_rad(self) -> float:
        """Current (unwrapped) azimuth of the angle filter; 0 before the start."""
        return float(self._angles.x[0]) if self._angles is not None else 0.0

    def predicted_range(self) -> tuple[float, float] | None:
        """Range and its sigma at the filter's time, or None before the first range."""
        if self._range is None:
            return None
        return float(self._range.x[0]), math.sqrt(float(self._range.P[0, 0]))

    def estimate_at(self, t_s: float, closing_speed_m_s: float = 0.0) -> Estimate | None:
        """The state extrapolated to ``t_s`` without changing the filter (None before the start)."""
        if self._angles is None or self.t_s is None:
            return None
        dt = max(t_s - self.t_s, 0.0)
        a = self._angles
        f2, q2 = _cv_matrices(dt, math.radians(self._cfg.angle_accel_sigma_deg_s2) ** 2)
        az = f2 @ a.x[:2]
        el = f2 @ a.x[2:]
        p_az = f2 @ a.P[:2, :2] @ f2.T + q2
        p_el = f2 @ a.P[2:, 2:] @ f2.T + q2
        rng = rate = speed = rsig = None
        if self._range is not None:
            fr, qr = _cv_matrices(dt, self._cfg.range_accel_sigma_m_s2**2)
            xr = fr @ self._range.x - np.array([dt * closing_speed_m_s, 0.0])
            pr = fr @ self._range.P @ fr.T + qr
            rng, speed, rsig = max(float(xr[0]), 0.0), float(xr[1]), math.sqrt(float(pr[0, 0]))
            rate = speed - closing_speed_m_s
        return Estimate(
            t_s=max(t_s, self.t_s),
            azimuth_rad=float(az[0]),
            azimuth_rate_rad_s=float(az[1]),
            elevation_rad=float(el[0]),
            elevation_rate_rad_s=float(el[1]),
            azimuth_sigma_rad=math.sqrt(float(p_az[0, 0])),
            elevation_sigma_rad=math.sqrt(float(p_el[0, 0])),
            range_m=rng,
            range_rate_m_s=rate,
            target_speed_along_m_s=speed,
            range_sigma_m=rsig,
        )
