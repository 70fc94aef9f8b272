"""Minimum-jerk trajectories: closed-form primitives per axis, vectorised over many candidates, and the
`Trajectory` message made from one. The planner samples them; the flight manager builds its takeoff,
hover and return legs from them.

After Mueller, Hehn and D'Andrea (2015): with jerk as the input, the optimal per-axis jerk is a
quadratic in time, j(t) = alpha/2 t^2 + beta t + gamma, so position is a quintic. The end state fixes
some of (position, velocity, acceleration); each free component adds a costate condition instead.
Cost is the mean squared jerk.

Arrays: M candidates, 3 axes; `coeffs` is (M, 3, 6), lowest power first, time from 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from actors.messages import Trajectory

END_REST = "rest"  # position given, velocity and acceleration zero
END_FREE_VELOCITY = "free_velocity"  # position given, acceleration zero, velocity free
END_FREE = "free"  # position given, velocity and acceleration free
END_BRAKE = "brake"  # position free, velocity and acceleration zero (stop as gently as T allows)
END_KINDS = (END_REST, END_FREE_VELOCITY, END_FREE, END_BRAKE)


@dataclass(frozen=True)
class Primitives:
    """A batch of per-axis quintics. `alpha`, `beta`, `gamma` are (M, 3); `duration_s` is (M,)."""

    coeffs: np.ndarray  # (M, 3, 6)
    duration_s: np.ndarray  # (M,)
    alpha: np.ndarray
    beta: np.ndarray
    gamma: np.ndarray

    def __len__(self) -> int:
        return len(self.duration_s)

    def take(self, idx) -> Primitives:
        idx = np.atleast_1d(idx)
        return Primitives(
            self.coeffs[idx], self.duration_s[idx], self.alpha[idx], self.beta[idx], self.gamma[idx]
        )

    def derivative_coeffs(self, order: int) -> np.ndarray:
        """Coefficients (M, 3, 6 - order) of the order-th time derivative."""
        c = self.coeffs
        for _ in range(order):
            c = c[..., 1:] * np.arange(1, c.shape[-1])
        return c

    def evaluate(self, t, order: int = 0) -> np.ndarray:
        """Derivative `order` (0 position .. 3 jerk) at times t: (S,) shared or (M, S); returns (M, 3, S)."""
        c = self.derivative_coeffs(order)
        t = np.asarray(t, float)
        if t.ndim == 1:
            t = np.broadcast_to(t, (len(self), t.shape[0]))
        out = np.zeros((len(self), 3, t.shape[1])) + c[:, :, -1:]
        for k in range(c.shape[-1] - 2, -1, -1):
            out = out * t[:, None, :] + c[:, :, k : k + 1]
        return out

    def position(self, t) -> np.ndarray:
        return self.evaluate(t, 0)

    def velocity(self, t) -> np.ndarray:
        return self.evaluate(t, 1)

    def acceleration(self, t) -> np.ndarray:
        return self.evaluate(t, 2)

    def jerk(self, t) -> np.ndarray:
        return self.evaluate(t, 3)

    def end_position(self) -> np.ndarray:
        return self.position(self.duration_s[:, None])[:, :, 0]

    def cost(self) -> np.ndarray:
        """Mean squared jerk over [0, T], summed over axes (closed form): (M,)."""
        a, b, g = self.alpha, self.beta, self.gamma
        T = self.duration_s[:, None]
        per_axis = g**2 + b * g * T + b**2 * T**2 / 3 + a * g * T**2 / 3 + a * b * T**3 / 4 + a**2 * T**4 / 20
        return per_axis.sum(axis=1)


def min_jerk(p0, v0, a0, pf, duration_s, end: str = END_REST, vf=None, af=None) -> Primitives:
    """Primitives from the initial states to the end states; inputs broadcast to (M, 3) and (M,).

    `end` chooses which end components are fixed (see END_KINDS); `vf`, `af` default to zero.
    For END_BRAKE, `pf` is ignored.
    """
    if end not in END_KINDS:
        raise ValueError(f"end: expected one of {', '.join(END_KINDS)}, got {end!r}")
    T = np.atleast_1d(np.asarray(duration_s, float))
    if np.any(~np.isfinite(T)) or np.any(T <= 0):
        raise ValueError("duration_s: expected positive finite durations")
    shape = np.broadcast_shapes(np.shape(p0), np.shape(v0), np.shape(a0), np.shape(pf), (len(T), 3))
    p0, v0, a0, pf = (np.broadcast_to(np.asarray(x, float), shape) for x in (p0, v0, a0, pf))
    vf = np.zeros(shape) if vf is None else np.broadcast_to(np.asarray(vf, float), shape)
    af = np.zeros(shape) if af is None else np.broadcast_to(np.asarray(af, float), shape)
    T = np.broadcast_to(T, shape[:1]) if len(T) == 1 else T
    t = T[:, None]
    dp = pf - p0 - v0 * t - 0.5 * a0 * t**2
    dv = vf - v0 - a0 * t
    da = af - a0
    if end == END_REST:
        alpha = (60 * t**2 * da - 360 * t * dv + 720 * dp) / t**5
        beta = (-24 * t**2 * da + 168 * t * dv - 360 * dp) / t**4
        gamma = (3 * t**2 * da - 24 * t * dv + 60 * dp) / t**3
    elif end == END_FREE_VELOCITY:
        alpha = (-15 * t**2 * da + 90 * dp) / (2 * t**5)
        beta = (15 * t**2 * da - 90 * dp) / (2 * t**4)
        gamma = (-3 * t**2 * da + 30 * dp) / (2 * t**3)
    elif end == END_FREE:
        alpha = 20 * dp / t**5
        beta = -20 * dp / t**4
        gamma = 10 * dp / t**3
    else:  # END_BRAKE
        alpha = np.zeros(shape)
        beta = (6 * t * da - 12 * dv) / t**3
        gamma = (-2 * t * da + 6 * dv) / t**2
    coeffs = np.stack([p0, v0, a0 / 2, gamma / 6, beta / 24, alpha / 120], axis=-1)
    return Primitives(coeffs, np.array(T, float), alpha, beta, gamma)


def trajectory_message(
    prims: Primitives, i: int, stamp_ns: int, start_ns: int, yaw_rad: float, kind: str
) -> Trajectory:
    """Primitive `i` of the batch as the one-segment trajectory the controller follows from `start_ns`."""
    return Trajectory(
        stamp_ns=int(stamp_ns),
        start_ns=int(start_ns),
        durations_s=(float(prims.duration_s[i]),),
        coeffs=np.array(prims.coeffs[i : i + 1]),
        yaw_rad=float(yaw_rad),
        kind=kind,
    )
