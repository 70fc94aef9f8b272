"""Whether minimum-jerk primitives are flyable: input limits (Mueller's recursive test) and top speed.

Input feasibility (mass-normalised thrust within [min, max], roll/pitch rate bounded by |jerk| / thrust)
is decided by recursive interval halving on bounds that are exact per axis; a section that is still
undecided below `min_section_s` counts as infeasible (Mueller, Hehn and D'Andrea 2015).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from actors.planner.polyroots import interval_max, interval_nonneg
from actors.trajectory import Primitives

GRAVITY_MPS2 = 9.81


@dataclass(frozen=True)
class InputLimits:
    """Mass-normalised thrust limits and the roll/pitch rate bound Mueller's test uses."""

    min_thrust_mps2: float = 4.0
    max_thrust_mps2: float = 16.0  # well below a 2.5 thrust-to-weight vehicle's 24, to leave room for control
    max_body_rate_rps: float = 4.0
    min_section_s: float = 0.02
    gravity_mps2: float = GRAVITY_MPS2


def _axis_extrema(c_acc: np.ndarray, c_jerk: np.ndarray, t1: np.ndarray, t2: np.ndarray):
    """Per-axis min and max of acceleration (a cubic) and max |jerk| (a quadratic) on [t1, t2].

    c_acc (S, 3, 4), c_jerk (S, 3, 3) lowest power first. Candidate times are the ends and the
    stationary points, clipped into the section (a clipped point just repeats an end).
    """
    j0, j1, j2 = c_jerk[..., 0], c_jerk[..., 1], c_jerk[..., 2]
    lo, hi = t1[:, None], t2[:, None]
    # roots of the jerk quadratic j2 t^2 + j1 t + j0 = 0 (the acceleration's stationary points)
    disc = j1**2 - 4 * j2 * j0
    sq = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        quad = np.abs(j2) > 1e-12
        r1 = np.where(quad, (-j1 + sq) / (2 * j2), np.where(np.abs(j1) > 1e-12, -j0 / j1, lo))
        r2 = np.where(quad, (-j1 - sq) / (2 * j2), r1)
        bad = quad & (disc < 0)
        r1 = np.where(bad, lo, r1)
        r2 = np.where(bad, lo, r2)
        # vertex of the jerk quadratic (its extremum)
        rv = np.where(quad, -j1 / (2 * j2), lo)
    ts = np.stack([np.broadcast_to(lo, r1.shape), np.broadcast_to(hi, r1.shape), r1, r2], axis=-1)
    ts = np.clip(np.nan_to_num(ts, nan=0.0), lo[..., None], hi[..., None])
    acc = c_acc[..., 0:1] + ts * (c_acc[..., 1:2] + ts * (c_acc[..., 2:3] + ts * c_acc[..., 3:4]))
    tj = np.stack([np.broadcast_to(lo, rv.shape), np.broadcast_to(hi, rv.shape), rv], axis=-1)
    tj = np.clip(np.nan_to_num(tj, nan=0.0), lo[..., None], hi[..., None])
    jer = c_jerk[..., 0:1] + tj * (c_jerk[..., 1:2] + tj * c_jerk[..., 2:3])
    return acc.min(axis=-1), acc.max(axis=-1), np.abs(jer).max(axis=-1)


def input_feasible(prims: Primitives, limits: InputLimits = InputLimits()) -> np.ndarray:
    """Mueller's recursive test, breadth first over all candidates' sections at once: bool (M,)."""
    m = len(prims)
    c_acc = prims.derivative_coeffs(2).copy()  # (M, 3, 4)
    c_acc[:, 2, 0] += limits.gravity_mps2  # thrust vector f = a - g, g = (0, 0, -9.81)
    c_jerk = prims.derivative_coeffs(3)
    fmin2, fmax2 = limits.min_thrust_mps2**2, limits.max_thrust_mps2**2
    verdict = np.zeros(m, dtype=np.int8)  # 0 undecided, 1 feasible so far, -1 infeasible
    idx = np.arange(m)
    t1 = np.zeros(m)
    t2 = prims.duration_s.astype(float).copy()
    pending = np.ones(m, dtype=np.int64)  # undecided sections per candidate
    while len(idx):
        lo_a, hi_a, jmax = _axis_extrema(c_acc[idx], c_jerk[idx], t1, t2)
        ub2 = np.maximum(lo_a**2, hi_a**2).sum(axis=1)
        straddle = (lo_a <= 0) & (hi_a >= 0)
        lb2 = np.where(straddle, 0.0, np.minimum(lo_a**2, hi_a**2)).sum(axis=1)
        # definitely infeasible: one axis alone exceeds the max, or the whole bound is below the min
        bad = (np.maximum(np.abs(lo_a), np.abs(hi_a)).max(axis=1) ** 2 > fmax2) | (ub2 < fmin2)
        # thrust at the two ends is exact
        for tt in (t1, t2):
            ca = c_acc[idx]
            f = ca[..., 0] + tt[:, None] * (
                ca[..., 1] + tt[:, None] * (ca[..., 2] + tt[:, None] * ca[..., 3])
            )
            f2 = (f**2).sum(axis=1)
            bad |= (f2 > fmax2) | (f2 < fmin2)
        with np.errstate(divide="ignore", invalid="ignore"):
            rate_ub = np.where(lb2 > 0, np.sqrt((jmax**2).sum(axis=1) / lb2), np.inf)
        good = ~bad & (ub2 <= fmax2) & (lb2 >= fmin2) & (rate_ub <= limits.max_body_rate_rps)
        half = 0.5 * (t2 - t1)
        too_short = ~bad & ~good & (half < limits.min_section_s)
        bad |= too_short
        np.minimum.at(verdict, idx[bad], -1)
        np.subtract.at(pending, idx[good], 1)
        split = ~bad & ~good & (verdict[idx] >= 0)
        # sections of candidates already known infeasible are dropped
        sidx, st1, st2 = idx[split], t1[split], t2[split]
        mid = 0.5 * (st1 + st2)
        np.add.at(pending, sidx, 1)  # one section became two
        idx = np.concatenate([sidx, sidx])
        t1 = np.concatenate([st1, mid])
        t2 = np.concatenate([mid, st2])
        keep = verdict[idx] >= 0
        idx, t1, t2 = idx[keep], t1[keep], t2[keep]
    return (verdict >= 0) & (pending <= 0)


def max_speed(prims: Primitives) -> np.ndarray:
    """Exact maximum speed over [0, T] from the roots of d/dt |v|^2 (degree 7): (M,)."""
    vmax2, _ = interval_max(_speed_squared(prims), np.zeros(len(prims)), prims.duration_s)
    return np.sqrt(np.maximum(vmax2, 0.0))


def speed_feasible(prims: Primitives, max_speed_mps: float) -> np.ndarray:
    """Whether each primitive's speed stays within `max_speed_mps` over [0, T]: bool (M,)."""
    sq = -_speed_squared(prims)
    sq[:, 0] += max_speed_mps**2
    return interval_nonneg(sq, np.zeros(len(prims)), prims.duration_s)


def _speed_squared(prims: Primitives) -> np.ndarray:
    """|v(t)|^2 as a polynomial of degree 8 per primitive: (M, 9)."""
    cv = prims.derivative_coeffs(1)  # (M, 3, 5)
    sq = np.zeros((len(prims), 9))
    for i in range(5):
        for j in range(5):
            sq[:, i + j] += (cv[:, :, i] * cv[:, :, j]).sum(axis=1)
    return sq
