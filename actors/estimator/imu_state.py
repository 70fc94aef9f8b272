"""The filter's state: IMU pose, velocity and biases, a window of cloned poses, one covariance.

Error state (right perturbation R = R_hat Exp(dtheta)), ordered
[dtheta, dv, dp, dbg, dba] (15) and then [dtheta_i, dp_i] (6) per clone. Gravity is -z.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from actors.estimator.so3 import exp_so3, exp_so3_rows, orthonormalize, skew_batch

GRAVITY = np.array([0.0, 0.0, -9.81])
IMU_DIM = 15
CLONE_DIM = 6
# IMU steps the covariance may lag behind the mean (0.32 s at 400 Hz). Images (27 steps apart at 15 Hz)
# and rest windows (80) bring it up to date sooner; without them, a camera that stops must not freeze
# the covariance that the flight manager watches.
MAX_WAITING_STEPS = 128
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
    # IMU steps whose covariance part waits for flush(), and the noise model they were taken with
    _steps: list = field(default_factory=list)
    _steps_noise: ImuNoiseModel | None = None

    def clone_index(self, k: int) -> int:
        return IMU_DIM + CLONE_DIM * k

    # -- propagation ------------------------------------------------------------------------
    def propagate(self, accel, gyro, dt, noise: ImuNoiseModel) -> None:
        """IMU steps, one or a batch (accel and gyro (N, 3), dt (N,)), by the midpoint rule (the
        inputs are the means over each step); steps with dt <= 0 are skipped."""
        dts = np.atleast_1d(np.asarray(dt, float)).tolist()
        accs = np.reshape(accel, (-1, 3)).tolist()
        gyros = np.reshape(gyro, (-1, 3)).tolist()
        self.propagate_steps([(*a, *g, h) for a, g, h in zip(accs, gyros, dts)], noise)

    def propagate_steps(self, steps, noise: ImuNoiseModel) -> None:
        """`propagate` for steps given as Python floats (ax, ay, az, wx, wy, wz, dt).

        The nominal state moves now, on Python floats: per step it is a few hundred flops on
        3-vectors, where each numpy call would cost more than its arithmetic. The covariance waits
        for `flush` (every use of it calls it first), which takes all the steps since the last one
        in a few batched numpy calls."""
        if self._steps and noise != self._steps_noise:
            self._propagate_covariance()
        self._steps_noise = noise
        bgx, bgy, bgz = self.gyro_bias.tolist()
        bax, bay, baz = self.accel_bias.tolist()
        r = self.rotation.ravel().tolist()
        vx, vy, vz = self.velocity.tolist()
        px, py, pz = self.position.tolist()
        gz = float(GRAVITY[2])
        waiting = self._steps
        elapsed = 0.0
        for ax, ay, az, wx, wy, wz, h in steps:
            if h <= 0.0:
                continue
            ax, ay, az = ax - bax, ay - bay, az - baz
            d = exp_so3_rows((wx - bgx) * h, (wy - bgy) * h, (wz - bgz) * h)
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
            d00, d01, d02, d10, d11, d12, d20, d21, d22 = d
            n = (
                r00 * d00 + r01 * d10 + r02 * d20,
                r00 * d01 + r01 * d11 + r02 * d21,
                r00 * d02 + r01 * d12 + r02 * d22,
                r10 * d00 + r11 * d10 + r12 * d20,
                r10 * d01 + r11 * d11 + r12 * d21,
                r10 * d02 + r11 * d12 + r12 * d22,
                r20 * d00 + r21 * d10 + r22 * d20,
                r20 * d01 + r21 * d11 + r22 * d21,
                r20 * d02 + r21 * d12 + r22 * d22,
            )
            # world acceleration: the mean of the rotations at the two ends applied to a, plus gravity
            awx = 0.5 * ((r00 + n[0]) * ax + (r01 + n[1]) * ay + (r02 + n[2]) * az)
            awy = 0.5 * ((r10 + n[3]) * ax + (r11 + n[4]) * ay + (r12 + n[5]) * az)
            awz = 0.5 * ((r20 + n[6]) * ax + (r21 + n[7]) * ay + (r22 + n[8]) * az) + gz
            hh = 0.5 * h * h
            px, py, pz = px + vx * h + awx * hh, py + vy * h + awy * hh, pz + vz * h + awz * hh
            vx, vy, vz = vx + awx * h, vy + awy * h, vz + awz * h
            waiting.append((*d, *r, ax, ay, az, h))
            r = n
            elapsed += h
        if len(waiting) >= MAX_WAITING_STEPS:
            self._propagate_covariance()
        if elapsed == 0.0:
            return
        self.rotation = np.array(r).reshape(3, 3)
        self.velocity = np.array([vx, vy, vz])
        self.position = np.array([px, py, pz])
        self.stamp_ns += int(round(elapsed * 1e9))

    def _propagate_covariance(self) -> None:
        """The IMU block over the waiting steps, P' = F P F^T + sum_k G_k Q_k G_k^T, with F the
        product of the steps' transitions and G_k that of the steps after k. The products come from a
        doubling scan (log2 N batched products instead of N single ones), and the noise sum is one
        product M M^T with M = [G_0 Q_0^1/2, ..., G_N-1 Q_N-1^1/2]. The clones' cross terms only
        need F, kept for `flush`."""
        n = len(self._steps)
        rows = np.fromiter(itertools.chain.from_iterable(self._steps), float, 22 * n).reshape(n, 22)
        self._steps = []  # each row: dr, r0 (row by row), bias-corrected accel, dt
        dr, r0 = rows[:, 0:9].reshape(n, 3, 3), rows[:, 9:18].reshape(n, 3, 3)
        a, t1 = rows[:, 18:21], rows[:, 21:22, None]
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
        suffix = phi  # suffix[k] becomes phi[N-1] ... phi[k]
        d = 1
        while d < n:
            suffix[: n - d] = suffix[d:] @ suffix[: n - d]
            d *= 2
        total = suffix[0]
        m = np.empty((n, IMU_DIM, IMU_DIM))  # G_k Q_k^1/2, G_k = suffix[k + 1] and G_N-1 = I
        m[:-1] = suffix[1:] * np.sqrt(t1[:-1] * _noise_rates(self._steps_noise))
        m[-1] = np.diag(np.sqrt(t1[-1, 0, 0] * _noise_rates(self._steps_noise)))
        m = np.swapaxes(m, 0, 1).reshape(IMU_DIM, -1)
        p = self.cov
        p[:IMU_DIM, :IMU_DIM] = total @ p[:IMU_DIM, :IMU_DIM] @ total.T + m @ m.T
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
        if not self.clones:
            return
        d = dx[IMU_DIM:].reshape(-1, CLONE_DIM)
        rot = orthonormalize(np.array([c.rotation @ exp_so3(d[k, 0:3]) for k, c in enumerate(self.clones)]))
        for k, c in enumerate(self.clones):
            c.rotation = rot[k]
            c.position = c.position + d[k, 3:6]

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
