"""Batched real roots and interval minima of polynomials (coefficients lowest power first).

Every query is first mapped onto tau in [0, 1] (t = lo + tau * (hi - lo)), so the coefficients are
comparable in size; a negligible leading coefficient is then replaced by a tiny one of the same sign,
which changes the polynomial by at most 1e-12 of its scale on [0, 1] and keeps the batch one degree.
Roots come from the eigenvalues of companion matrices, which numpy computes for the whole stack at once.
"""

from __future__ import annotations

from math import comb

import numpy as np

_EPS_LEAD = 1e-12
_IMAG_TOL = 1e-7


def _shift_matrix(degree: int) -> np.ndarray:
    """B[k, j] = C(k, j): the binomial weights of (lo + h tau)^k."""
    b = np.zeros((degree + 1, degree + 1))
    for k in range(degree + 1):
        for j in range(k + 1):
            b[k, j] = comb(k, j)
    return b


_SHIFT = {d: _shift_matrix(d) for d in range(1, 12)}


def reparametrise(coeffs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Coefficients of q(tau) = p(lo + tau (hi - lo)); coeffs (N, D), lo and hi (N,)."""
    coeffs = np.asarray(coeffs, float)
    n, d1 = coeffs.shape
    deg = d1 - 1
    lo = np.asarray(lo, float).reshape(n, 1)
    h = (np.asarray(hi, float) - lo[:, 0]).reshape(n, 1)
    k = np.arange(d1)
    # term k contributes c_k C(k, j) lo^(k-j) h^j to power j
    lo_pow = (lo ** k[None, :])[:, np.clip(k[:, None] - k[None, :], 0, None)]  # (N, k, j): lo^(k-j)
    mask = (k[:, None] >= k[None, :]).astype(float)
    w = _SHIFT[deg][None] * lo_pow * mask[None]
    out = np.einsum("nk,nkj->nj", coeffs, w)
    return out * h ** k[None, :]


def polyval(coeffs: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Evaluate each row of coefficients (N, D) at its own times t (N, S) by Horner's rule."""
    coeffs = np.asarray(coeffs, float)
    t = np.asarray(t, float)
    out = np.broadcast_to(coeffs[:, -1:], t.shape).copy()
    for c in range(coeffs.shape[1] - 2, -1, -1):
        out = out * t + coeffs[:, c : c + 1]
    return out


def polyder(coeffs: np.ndarray) -> np.ndarray:
    k = np.arange(1, coeffs.shape[-1])
    return coeffs[..., 1:] * k


def unit_roots(coeffs: np.ndarray) -> np.ndarray:
    """Real roots in [0, 1] of each row (N, D); (N, D-1) with NaN where there is none."""
    coeffs = np.asarray(coeffs, float)
    n, d1 = coeffs.shape
    deg = d1 - 1
    if n == 0 or deg < 1:
        return np.full((n, max(deg, 0)), np.nan)
    scale = np.max(np.abs(coeffs), axis=1)
    alive = scale > 0
    safe_scale = np.where(alive, scale, 1.0)
    c = coeffs / safe_scale[:, None]
    lead = c[:, -1]
    tiny = np.abs(lead) < _EPS_LEAD
    c[:, -1] = np.where(tiny, np.where(lead < 0, -_EPS_LEAD, _EPS_LEAD), lead)
    if deg == 1:
        r = (-c[:, 0] / c[:, 1])[:, None].astype(complex)
    else:
        comp = np.zeros((n, deg, deg))
        comp[:, 1:, :-1] = np.eye(deg - 1)
        comp[:, :, -1] = -c[:, :-1] / c[:, -1:]
        r = np.linalg.eigvals(comp)
    real = np.abs(r.imag) <= _IMAG_TOL * (1.0 + np.abs(r.real))
    x = r.real
    ok = real & (x >= -1e-9) & (x <= 1 + 1e-9) & alive[:, None]
    return np.where(ok, np.clip(x, 0.0, 1.0), np.nan)


def _unit_min(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum of each polynomial (N, D) on [0, 1] and the tau where it is taken."""
    taus = unit_roots(polyder(q))
    cand = np.concatenate([np.zeros((len(q), 1)), np.ones((len(q), 1)), np.nan_to_num(taus, nan=0.0)], axis=1)
    vals = polyval(q, cand)
    i = np.argmin(vals, axis=1)
    rows = np.arange(len(q))
    return vals[rows, i], cand[rows, i]


def interval_min(coeffs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum of each polynomial on [lo, hi] and the time where it is taken: (N,), (N,)."""
    v, tau = _unit_min(reparametrise(coeffs, lo, hi))
    lo = np.asarray(lo, float)
    return v, lo + tau * (np.asarray(hi, float) - lo)


def _bernstein_matrix(degree: int) -> np.ndarray:
    """M[i, j] = C(i, j) / C(n, j): Bernstein coefficients on [0, 1] are M @ monomial coefficients."""
    m = np.zeros((degree + 1, degree + 1))
    for i in range(degree + 1):
        for j in range(i + 1):
            m[i, j] = comb(i, j) / comb(degree, j)
    return m


_BERNSTEIN = {d: _bernstein_matrix(d) for d in range(1, 12)}


def interval_nonneg(coeffs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Whether each polynomial is >= 0 on all of [lo, hi]: bool (N,). The Bernstein coefficients on the
    interval bound the polynomial from below (all >= 0: it is) and its ends are exact (one < 0: it is
    not), which settles most rows without roots; the rest go by the exact minimum."""
    q = reparametrise(coeffs, lo, hi)
    if not len(q):
        return np.zeros(0, bool)
    b = q @ _BERNSTEIN[q.shape[1] - 1].T
    yes = b.min(axis=1) >= 0
    ends = np.stack([q[:, 0], q.sum(axis=1)], axis=1)  # q(0), q(1)
    out = yes.copy()
    open_ = np.nonzero(~yes & (ends.min(axis=1) >= 0))[0]
    if len(open_):
        out[open_] = _unit_min(q[open_])[0] >= 0
    return out


def interval_max(coeffs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v, t = interval_min(-np.asarray(coeffs, float), lo, hi)
    return -v, t


def interval_roots(coeffs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Real roots of each polynomial in [lo, hi], as times (N, D-1) with NaN padding."""
    q = reparametrise(coeffs, lo, hi)
    taus = unit_roots(q)
    lo = np.asarray(lo, float)[:, None]
    return lo + taus * (np.asarray(hi, float)[:, None] - lo)
