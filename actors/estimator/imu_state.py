"""The filter's state: IMU pose, velocity and biases, a window of cloned poses, one covariance.

Error state (right perturbation R = R_hat Exp(dtheta)), ordered
[dtheta, dv, dp, dbg, dba] (15) and then [dtheta_i, dp_i] (6) per clone. Gravity is -z.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from actors.estimator.so3 import exp_so3, orthonormalize, skew

GRAVITY = np.array([0.0, 0.0, -9.81])
IMU_DIM = 15
CLONE_DIM = 6


@dataclass(frozen=True)
class ImuNoiseModel:
    """Continuous-time noise densities of the IMU the filter assumes (defaults: the D455's BMI055 class)."""

    accel_noise_density: float = 2.0e-3  # m/s^2/sqrt(Hz)
    gyro_noise_density: float = 2.4e-4  # rad/s/sqrt(Hz)
    accel_bias_random_walk: float = 4.0e-4  # m/s^3/sqrt(Hz)
    gyro_bias_random_walk: float = 4.8e-5  # rad/s^2/sqrt(Hz)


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
    cov: np.ndarray  # (15 + 6 N) square
    clones: list[Clone] = field(default_factory=list)
    _phi: np.ndarray | None = None  # transition since the cross terms were last brought up to date

    def clone_index(self, k: int) -> int:
        return IMU_DIM + CLONE_DIM * k

    # -- propagation ------------------------------------------------------------------------
    def propagate(self, accel: np.ndarray, gyro: np.ndarray, dt: float, noise: ImuNoiseModel) -> None:
        """One IMU step: nominal state by the midpoint rule, covariance to first order."""
        if dt <= 0:
            return
        w = gyro - self.gyro_bias
        a = accel - self.accel_bias
        r0 = self.rotation
        dr = exp_so3(w * dt)
        r1 = r0 @ dr
        acc_world = 0.5 * (r0 + r1) @ a + GRAVITY
        self.position = self.position + self.velocity * dt + 0.5 * acc_world * dt * dt
        self.velocity = self.velocity + acc_world * dt
        self.rotation = r1

        phi = np.eye(IMU_DIM)
        phi[0:3, 0:3] = dr.T
        phi[0:3, 9:12] = -np.eye(3) * dt
        phi[3:6, 0:3] = -r0 @ skew(a) * dt
        phi[3:6, 12:15] = -r0 * dt
        phi[6:9, 3:6] = np.eye(3) * dt
        phi[6:9, 0:3] = -0.5 * r0 @ skew(a) * dt * dt
        phi[6:9, 12:15] = -0.5 * r0 * dt * dt
        q = np.zeros(IMU_DIM)
        q[0:3] = noise.gyro_noise_density**2 * dt
        q[3:6] = noise.accel_noise_density**2 * dt
        q[9:12] = noise.gyro_bias_random_walk**2 * dt
        q[12:15] = noise.accel_bias_random_walk**2 * dt
        p = self.cov
        p[:IMU_DIM, :IMU_DIM] = phi @ p[:IMU_DIM, :IMU_DIM] @ phi.T + np.diag(q)
        if p.shape[0] > IMU_DIM:  # the clones' cross terms take the product of the steps at the next use
            self._phi = phi if self._phi is None else phi @ self._phi
        self.stamp_ns += int(round(dt * 1e9))

    def flush(self) -> None:
        """Apply the transition accumulated since the last image to the IMU-clone cross covariance."""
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
