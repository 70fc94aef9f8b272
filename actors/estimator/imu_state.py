"""The filter's state: IMU pose, velocity and biases, a window of cloned poses, one covariance.

Error state (right perturbation R = R_hat Exp(dtheta)), ordered
[dtheta, dv, dp, dbg, dba] (15) and then [dtheta_i, dp_i] (6) per clone. Gravity is -z.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from actors.estimator.so3 import exp_so3, exp_so3_batch, orthonormalize, skew_batch

GRAVITY = np.array([0.0, 0.0, -9.81])
IMU_DIM = 15
CLONE_DIM = 6
_EYE3 = np.eye(3)
_EYE15 = np.eye(IMU_DIM)
_THETA_BA = np.r_[0:3, 12:15]


@dataclass(frozen=True)
class ImuNoiseModel:
    """Continuous-time noise densities of the IMU the filter assumes (defaults: the D455's BMI055 class)."""

    accel_noise_density: float = 2.0e-3  # m/s^2/sqrt(Hz)
    gyro_noise_density: float = 2.4e-4  # rad/s/sqrt(Hz)
    accel_bias_random_walk: float = 4.0e-4  # m/s^3/sqrt(Hz)
    gyro_bias_random_walk: float = 4.8e-5  # rad/s^2/sqrt(Hz)


@lru_cache(maxsize=8)
def _noise_rates(noise: ImuNoiseModel) -> np.ndarray:
    """The diagonal of the discrete process noise per second of a step."""
    q = np.zeros(IMU_DIM)
    q[0:3] = noise.gyro_noise_density**2
    q[3:6] = noise.accel_noise_density**2
    q[9:12] = noise.gyro_bias_random_walk**2
    q[12:15] = noise.accel_bias_random_walk**2
    return q


@dataclass
class Clone:
    stamp_ns: int
    rotation: np.ndarray  # world_from_body
    position: np.ndarray


@dataclass
class FilterState:
    stamp_ns: int
    rotation: np.ndarray  # world_from_body (3, 3)
    velocity: np.ndarray
    position: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    cov: np.ndarray  # (15 + 6 N) square; up to date after flush()
    clones: list[Clone] = field(default_factory=list)
    _phi: np.ndarray | None = None  # transition since the cross terms were last brought up to date
    # IMU steps whose covariance part waits for flush(): (dr, r0, bias-corrected accel, dt, Q diagonal)
    _steps: list = field(default_factory=list)

    def clone_index(self, k: int) -> int:
        return IMU_DIM + CLONE_DIM * k

    # -- propagation ------------------------------------------------------------------------
    def propagate(self, accel, gyro, dt, noise: ImuNoiseModel) -> None:
        """IMU steps, one or a batch (accel and gyro (N, 3), dt (N,)), by the midpoint rule; steps
        with dt <= 0 are skipped.

        The nominal state moves now. The covariance waits for `flush`, which every use of it calls
        first: then all the steps since the last one are taken together, which matters because at
        these sizes a numpy call costs more than its arithmetic."""
        dt = np.atleast_1d(np.asarray(dt, float))
        accel, gyro = np.reshape(accel, (-1, 3)), np.reshape(gyro, (-1, 3))
        if not (dt > 0).all():
            keep = dt > 0
            accel, gyro, dt = accel[keep], gyro[keep], dt[keep]
        n = len(dt)
        if n == 0:
            return
        t1 = dt[:, None]
        a = accel - self.accel_bias
        dr = exp_so3_batch((gyro - self.gyro_bias) * t1)
        rot = np.empty((n + 1, 3, 3))
        rot[0] = self.rotation
        for k in range(n):
            np.matmul(rot[k], dr[k], out=rot[k + 1])
        r0 = rot[:-1]
        dv = (0.5 * np.einsum("kij,kj->ki", r0 + rot[1:], a) + GRAVITY) * t1  # world acceleration x dt
        # p' = p + v T + sum_k (sum_{j<k} dv_j + dv_k / 2) dt_k: the midpoint rule summed over the steps
        cum = np.cumsum(dv, axis=0)
        self.position = self.position + self.velocity * dt.sum() + dt @ (cum - 0.5 * dv)
        self.velocity = self.velocity + cum[-1]
        self.rotation = rot[-1]
        self._steps.append((dr, r0, a, t1, t1 * _noise_rates(noise)))
        self.stamp_ns += int(round(float(dt.sum()) * 1e9))

    def _propagate_covariance(self) -> None:
        """The IMU block over the waiting steps, P' = F P F^T + sum_k G_k Q_k G_k^T, with F the
        product of the steps' transitions and G_k that of the steps after k: one 15x15 product a step.
        The clones' cross terms only need F, kept for `flush`."""
        steps, self._steps = self._steps, []
        if len(steps) == 1:
            dr, r0, a, t1, q = steps[0]
        else:
            dr, r0, a, t1, q = (np.concatenate(parts) for parts in zip(*steps))
        n = len(dr)
        t1 = t1[:, :, None]
        ra = np.concatenate([r0 @ skew_batch(a), r0], axis=2)  # (N, 3, 6): columns theta, then ba
        eye_dt = _EYE3 * t1
        # phi_k: dtheta' = dr^T dtheta - dt dbg; dv' = dv - r0 [a]x dt dtheta - r0 dt dba;
        # dp' = dp + dt dv and the same two terms with dt^2 / 2.
        phi = np.tile(_EYE15, (n, 1, 1))
        phi[:, 0:3, 0:3] = np.swapaxes(dr, 1, 2)
        phi[:, 0:3, 9:12] = -eye_dt
        phi[:, 6:9, 3:6] = eye_dt
        phi[:, 3:6, _THETA_BA] = -ra * t1
        phi[:, 6:9, _THETA_BA] = -ra * (0.5 * t1 * t1)
        after = np.empty_like(phi)  # after[k]: the transition of the steps after k
        after[-1] = _EYE15
        for k in range(n - 2, -1, -1):
            np.matmul(after[k + 1], phi[k + 1], out=after[k])
        total = after[0] @ phi[0]
        p = self.cov
        p[:IMU_DIM, :IMU_DIM] = total @ p[:IMU_DIM, :IMU_DIM] @ total.T + (
            (after * q[:, None, :]) @ np.swapaxes(after, 1, 2)
        ).sum(axis=0)
        if p.shape[0] > IMU_DIM:
            self._phi = total if self._phi is None else total @ self._phi

    def flush(self) -> None:
        """Bring the covariance up to date: the IMU block over the waiting IMU steps, then the
        IMU-clone cross terms over the transition accumulated since they were last used."""
        if self._steps:
            self._propagate_covariance()
        if self._phi is not None:
            p = self.cov
            p[:IMU_DIM, IMU_DIM:] = self._phi @ p[:IMU_DIM, IMU_DIM:]
            p[IMU_DIM:, :IMU_DIM] = p[:IMU_DIM, IMU_DIM:].T
            self._phi = None

    # -- the window of clones -------------------------------------------------------------------
    def augment(self) -> None:
        """Clone the current pose (stochastic cloning keeps its correlation with everything else)."""
        self.flush()
        n = self.cov.shape[0]
        j = np.zeros((CLONE_DIM, n))
        j[0:3, 0:3] = np.eye(3)
        j[3:6, 6:9] = np.eye(3)
        new = np.zeros((n + CLONE_DIM, n + CLONE_DIM))
        new[:n, :n] = self.cov
        new[n:, :n] = j @ self.cov
        new[:n, n:] = new[n:, :n].T
        new[n:, n:] = j @ self.cov @ j.T
        self.cov = new
        self.clones.append(Clone(self.stamp_ns, self.rotation.copy(), self.position.copy()))

    def marginalize(self, k: int) -> None:
        """Drop clone k from the state and the covariance."""
        self.flush()
        i = self.clone_index(k)
        keep = np.r_[0:i, i + CLONE_DIM : self.cov.shape[0]]
        self.cov = self.cov[np.ix_(keep, keep)]
        del self.clones[k]

    # -- updates ----------------------------------------------------------------------------------
    def correct(self, dx: np.ndarray) -> None:
        self.rotation = orthonormalize(self.rotation @ exp_so3(dx[0:3]))
        self.velocity = self.velocity + dx[3:6]
        self.position = self.position + dx[6:9]
        self.gyro_bias = self.gyro_bias + dx[9:12]
        self.accel_bias = self.accel_bias + dx[12:15]
        for k, c in enumerate(self.clones):
            i = self.clone_index(k)
            c.rotation = orthonormalize(c.rotation @ exp_so3(dx[i : i + 3]))
            c.position = c.position + dx[i + 3 : i + 6]

    def ekf_update(self, h: np.ndarray, r: np.ndarray, sigma, max_gamma: float | None = None) -> bool:
        """A linear update with independent measurement noise (one sigma, or one per row); Joseph form
        keeps P symmetric and positive. With `max_gamma`, a residual whose Mahalanobis norm r^T S^-1 r
        exceeds it is refused (False) and the state left alone."""
        self.flush()
        p = self.cov
        var = np.broadcast_to(np.square(np.asarray(sigma, float)), (len(r),))
        s = h @ p @ h.T + np.diag(var)
        if max_gamma is not None and float(r @ np.linalg.solve(s, r)) > max_gamma:
            return False
        k = np.linalg.solve(s, h @ p).T
        self.correct(k @ r)
        ikh = np.eye(p.shape[0]) - k @ h
        p = ikh @ p @ ikh.T + (k * var) @ k.T
        self.cov = 0.5 * (p + p.T)
        return True
