"""Zero-velocity updates: detect rest from the IMU alone and tell the filter it is not moving.

At rest nothing visual constrains the filter (the view from the ground is often bare soil and sky),
so without these the covariance grows for as long as the vehicle sits there, and the chi-square gate
then lets through whatever a feature track claims at takeoff. The detector keeps the estimator
self-contained (no flight phase needed): over a window of IMU samples, the accelerometer and gyro
must scatter no more than their white noise allows, the mean specific force must be g, the
bias-corrected rate near zero, and the filter's own speed small (an IMU cannot tell a steady cruise
from rest; the speed test can). Last, the update itself must pass a chi-square test: the mean
specific force must point where the filter's attitude says gravity is, which catches the slow start
of an acceleration that a scatter or a norm test cannot see.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from actors.estimator.imu_state import GRAVITY, FilterState, ImuNoiseModel
from actors.estimator.msckf import chi2_threshold
from actors.estimator.so3 import skew


@dataclass(frozen=True)
class ZuptConfig:
    enabled: bool = True
    window_s: float = 0.2  # samples per decision; windows do not overlap, so their means are independent
    noise_variance_factor: float = 2.0  # sample variance allowed, in units of the white-noise variance
    max_norm_error_mps2: float = 0.05  # | |mean specific force - accel bias| - g |
    max_rate_rps: float = 0.01  # |mean gyro - gyro bias|
    max_speed_mps: float = 0.2  # the filter's speed must already be small
    velocity_sigma_mps: float = 0.005
    chi2_prob: float = 0.99


@dataclass
class Window:
    """Mean and scatter of one window of IMU samples."""

    n: int
    rate_hz: float
    accel_mean: np.ndarray
    gyro_mean: np.ndarray
    accel_var: float  # per-axis sample variance, averaged over the axes
    gyro_var: float


class RestDetector:
    """Collects IMU samples into consecutive windows; `add` returns a finished window, else None."""

    def __init__(self, config: ZuptConfig) -> None:
        self.config = config
        self._stamps: list[int] = []
        self._acc: list[np.ndarray] = []
        self._gyro: list[np.ndarray] = []

    def add(self, stamp_ns: int, accel: np.ndarray, gyro: np.ndarray) -> Window | None:
        self._stamps.append(stamp_ns)
        self._acc.append(accel)
        self._gyro.append(gyro)
        span_s = (stamp_ns - self._stamps[0]) * 1e-9
        if span_s < self.config.window_s or len(self._stamps) < 8:
            return None
        a, g = np.array(self._acc), np.array(self._gyro)
        n = len(a)
        w = Window(
            n,
            (n - 1) / span_s,
            a.mean(axis=0),
            g.mean(axis=0),
            float(a.var(axis=0, ddof=1).mean()),
            float(g.var(axis=0, ddof=1).mean()),
        )
        self._stamps, self._acc, self._gyro = [], [], []
        return w

    def at_rest(self, w: Window, state: FilterState, noise: ImuNoiseModel) -> bool:
        c = self.config
        var_a = noise.accel_noise_density**2 * w.rate_hz  # per-sample white-noise variance
        var_g = noise.gyro_noise_density**2 * w.rate_hz
        return bool(
            w.accel_var <= c.noise_variance_factor * var_a
            and w.gyro_var <= c.noise_variance_factor * var_g
            and abs(np.linalg.norm(w.accel_mean - state.accel_bias) - np.linalg.norm(GRAVITY))
            <= c.max_norm_error_mps2
            and np.linalg.norm(w.gyro_mean - state.gyro_bias) <= c.max_rate_rps
            and np.linalg.norm(state.velocity) <= c.max_speed_mps
        )


def zupt_update(state: FilterState, w: Window, noise: ImuNoiseModel, config: ZuptConfig) -> bool:
    """Velocity zero; the window's mean rate is the gyro bias; its mean specific force is R^T g + b_a.

    The last two rows keep tilt and the accelerometer bias consistent with gravity while at rest
    (only their combination is observable, and the update says no more than that). Returns False,
    and leaves the state alone, when the residual fails its chi-square test (the vehicle moves).
    """
    n = state.cov.shape[0]
    up = -GRAVITY
    u = state.rotation.T @ up
    h = np.zeros((9, n))
    h[0:3, 3:6] = np.eye(3)
    h[3:6, 9:12] = np.eye(3)
    h[6:9, 0:3] = skew(u)
    h[6:9, 12:15] = np.eye(3)
    r = np.concatenate([-state.velocity, w.gyro_mean - state.gyro_bias, w.accel_mean - state.accel_bias - u])
    sg = noise.gyro_noise_density * np.sqrt(w.rate_hz / w.n)  # sigma of a mean of n samples
    sa = noise.accel_noise_density * np.sqrt(w.rate_hz / w.n)
    sigma = np.r_[np.full(3, config.velocity_sigma_mps), np.full(3, sg), np.full(3, sa)]
    return state.ekf_update(h, r, sigma, max_gamma=chi2_threshold(config.chi2_prob, len(r)))
