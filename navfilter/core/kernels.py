"""Compiled loops (numba): the particle filter's per-particle arithmetic and the EKF's small
matrix algebra.

A NumPy expression over a cloud walks the whole ``(N, DIM)`` array once per operation; the motion
model alone is about twenty such passes. These kernels make one pass, with the same formulas
(``navfilter.core.motion``'s docstring). On the EKF's 9 × 9 matrices every NumPy call costs
about a microsecond of dispatch whatever its size: an update is one compiled call instead of
about thirty. State order: x, y, ψ, vx, vy, b_ψ, b_ax, b_ay, z. Compiled on first use and cached
beside this file (``cache=True``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

__all__ = [
    "bilinear_at", "ekf_accept", "ekf_update", "field_log_density_sum", "gaussian_log_density",
    "mean_pose", "motion_step", "perturb", "propagate_cloud", "weighted_mean_cov",
]


@njit(cache=True)
def _wrap(a: float) -> float:
    """To (−π, π]: ``π − mod(π − a, 2π)`` (Python's float modulo, as ``np.mod``)."""
    t = math.pi - a
    if not (0.0 <= t < 2.0 * math.pi):
        t = t % (2.0 * math.pi)
    return math.pi - t


@njit(cache=True)
def _step_row(
    x: NDArray[np.float64], out: NDArray[np.float64], ab0: float, ab1: float, yaw_rate: float,
    vz: float, dt: float, decay: float, phi1: float, phi2: float,
) -> tuple[float, float, float, float]:
    """``out = f(x, u, Δt)`` of one state (the motion model, :func:`propagate_cloud`); returns
    ``(cos ψ_m, sin ψ_m, a_mx, a_my)`` for the Jacobian."""
    psi_m = x[2] + 0.5 * yaw_rate * dt
    c, s = math.cos(psi_m), math.sin(psi_m)
    amx, amy = _step_row_cs(x, out, c, s, ab0, ab1, yaw_rate, vz, dt, decay, phi1, phi2)
    return c, s, amx, amy


@njit(cache=True)
def _step_row_cs(
    x: NDArray[np.float64], out: NDArray[np.float64], c: float, s: float, ab0: float, ab1: float,
    yaw_rate: float, vz: float, dt: float, decay: float, phi1: float, phi2: float,
) -> tuple[float, float]:
    """:func:`_step_row` given ``(cos ψ_m, sin ψ_m)``; returns ``(a_mx, a_my)``."""
    ex, ey = ab0 - x[6], ab1 - x[7]
    amx, amy = c * ex - s * ey, s * ex + c * ey
    out[0] = x[0] + phi1 * x[3] + phi2 * amx
    out[1] = x[1] + phi1 * x[4] + phi2 * amy
    out[2] = _wrap(x[2] + yaw_rate * dt)
    out[3] = decay * x[3] + phi1 * amx
    out[4] = decay * x[4] + phi1 * amy
    out[5] = _wrap(x[5])
    out[6] = x[6]
    out[7] = x[7]
    out[8] = x[8] + vz * dt
    return amx, amy


@njit(cache=True)
def motion_step(
    x: NDArray[np.float64], ab0: float, ab1: float, yaw_rate: float, vz: float, dt: float,
    decay: float, phi1: float, phi2: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(f(x), F = ∂f/∂x)`` of one state: ``F`` is the identity plus φ₁ I and e^{−cΔt} I on the
    velocity, ``J a_m = (−a_my, a_mx)`` on the yaw column (times φ₂ for the position, φ₁ for
    the velocity) and ``−φ R(ψ_m)`` on the bias columns."""
    out = np.empty(9)
    c, s, amx, amy = _step_row(x, out, ab0, ab1, yaw_rate, vz, dt, decay, phi1, phi2)
    F = np.eye(9)
    F[0, 3] = F[1, 4] = phi1
    F[3, 3] = F[4, 4] = decay
    F[0, 2], F[1, 2] = -phi2 * amy, phi2 * amx
    F[3, 2], F[4, 2] = -phi1 * amy, phi1 * amx
    for row, phi in ((0, phi2), (3, phi1)):
        F[row, 6], F[row, 7] = -phi * c, phi * s
        F[row + 1, 6], F[row + 1, 7] = -phi * s, -phi * c
    return out, F


@njit(cache=True)
def propagate_cloud(
    x: NDArray[np.float64], ab0: float, ab1: float, yaw_rate: float, vz: float, dt: float,
    decay: float, phi1: float, phi2: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``x' = f(x, u, Δt)`` for every row: :meth:`ImuDrivenPlanar.f` (``ψ_m = ψ + ½ψ̇Δt``,
    ``a_m = R(ψ_m)(a_b − b_a)``, ``p' = p + φ₁v + φ₂a_m``, ``v' = e^{−cΔt}v + φ₁a_m``,
    ``ψ' = ψ + ψ̇Δt``, ``z' = z + v_zΔt``, angles wrapped).

    Returns ``(x', m)`` with ``m = (max|x'_ij|, max|vx|, max|vy|, max|b_ax|, max|b_ay|)`` over
    the cloud; ``m[0]`` is NaN when any element is NaN.
    """
    n, d = x.shape
    out = np.empty((n, d))
    m = np.zeros(5)
    nan = False
    psi_m = np.empty(n)
    for i in range(n):
        psi_m[i] = x[i, 2] + 0.5 * yaw_rate * dt
    c, s = _cos_sin(psi_m)
    for i in range(n):
        _step_row_cs(x[i], out[i], c[i], s[i], ab0, ab1, yaw_rate, vz, dt, decay, phi1, phi2)
        for j in range(d):
            v = abs(out[i, j])
            if v > m[0]:
                m[0] = v
            elif not v == v:
                nan = True
        for q, j in enumerate((3, 4, 6, 7)):
            v = abs(out[i, j])
            if v > m[q + 1]:
                m[q + 1] = v
    if nan:
        m[0] = math.nan
    return out, m


_TWO_PI = 2.0 * math.pi
_INV_TWO_PI = 1.0 / _TWO_PI
# Taylor series of sin and cos in Horner form: d (1 − d²/(2·3) (1 − d²/(4·5) (…))) to d¹⁵ and
# 1 − d²/(1·2) (1 − d²/(3·4) (…)) to d¹⁶; for |d| ≤ π/4 both are within 2e-16 of libm's.
_S1, _S2, _S3, _S4, _S5, _S6, _S7 = 1 / 6, 1 / 20, 1 / 42, 1 / 72, 1 / 110, 1 / 156, 1 / 210
_C1, _C2, _C3, _C4 = 1 / 2, 1 / 12, 1 / 30, 1 / 56
_C5, _C6, _C7, _C8 = 1 / 90, 1 / 132, 1 / 182, 1 / 240


@njit(inline="always")
def _sin_cos_series(d: float) -> tuple[float, float]:
    """``(sin d / d, cos d)`` from their series (above), for ``|d| ≤ π/4``: the caller
    multiplies by ``d`` where its sum wants it. Inlined into the caller before compilation, so
    that it vectorises there under the caller's floating-point flags."""
    d2 = d * d
    return ((1.0 - d2 * _S1 * (1.0 - d2 * _S2 * (1.0 - d2 * _S3 * (1.0 - d2 * _S4 * (
        1.0 - d2 * _S5 * (1.0 - d2 * _S6 * (1.0 - d2 * _S7))))))),
            1.0 - d2 * _C1 * (1.0 - d2 * _C2 * (1.0 - d2 * _C3 * (1.0 - d2 * _C4 * (
                1.0 - d2 * _C5 * (1.0 - d2 * _C6 * (1.0 - d2 * _C7 * (1.0 - d2 * _C8))))))))


@njit(inline="always")
def _wrapped_offset(a: float, r: float) -> float:
    """``a ⊖ r`` in [−π, π] by ``d − 2π rint(d / 2π)``: branch-free, so loops over it vectorise."""
    d = a - r
    return d - _TWO_PI * np.rint(d * _INV_TWO_PI)


@njit(cache=True)
def _cos_sin(a: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(cos a, sin a)`` elementwise. By rotation about the first element ``r``:
    ``cos(r + d) = cos r cos d − sin r sin d`` (and ``sin`` alike), ``d = a ⊖ r``, with ``sin d``
    and ``cos d`` from their series while every ``|d| ≤ π/4`` (a cloud's headings): the loop
    vectorises (2.2× faster propagation of 5 000 particles), within 1e-15 of libm's (the
    rounding of the 2π in ``⊖``), else libm's."""
    n = len(a)
    c, s = np.empty(n), np.empty(n)
    if n == 0:
        return c, s
    r = a[0]
    d_max = 0.0
    for i in range(n):  # d into s, for now
        s[i] = _wrapped_offset(a[i], r)
        d_max = max(d_max, abs(s[i]))
    if not d_max <= 0.25 * math.pi:
        for i in range(n):
            c[i], s[i] = math.cos(a[i]), math.sin(a[i])
        return c, s
    cr, sr = math.cos(r), math.sin(r)
    for i in range(n):
        d = s[i]
        sinc, cd = _sin_cos_series(d)
        sd = d * sinc
        c[i] = cr * cd - sr * sd
        s[i] = sr * cd + cr * sd
    return c, s


@njit(cache=True, fastmath={"reassoc", "contract"})
def _circular_mean(x: NDArray[np.float64], j: int, w: NDArray[np.float64]) -> float:
    """``atan2(Σ w sin x, Σ w cos x)`` of column ``j``, in (−π, π].

    By rotation, ``= r + atan2(Σ w sin d, Σ w cos d)`` with ``d = x ⊖ r`` about the first row's
    ``r``; while every ``|d| ≤ π/4`` (a cloud narrower than ±45°) ``sin d`` and ``cos d`` come
    from their series, which vectorises (2.5× faster than libm's over 5 000 rows), else from libm.
    """
    n = x.shape[0]
    r = x[0, j]
    s = c = d_max = 0.0
    for i in range(n):
        d = _wrapped_offset(x[i, j], r)
        sinc, cd = _sin_cos_series(d)
        s += w[i] * d * sinc
        c += w[i] * cd
        d_max = max(d_max, abs(d))
    if d_max <= 0.25 * math.pi:
        return _wrap(r + math.atan2(s, c))
    s = c = 0.0
    for i in range(n):
        s += w[i] * math.sin(x[i, j])
        c += w[i] * math.cos(x[i, j])
    return math.atan2(s, c)


@njit(cache=True)
def _residuals_t(x: NDArray[np.float64], mean: NDArray[np.float64],
                 angular: NDArray[np.bool_]) -> NDArray[np.float64]:
    """``eᵀ`` (k, N), ``e_i = x_i ⊖ μ`` (the ``angular`` columns wrapped): transposed, so that
    each column's residuals are contiguous for the sums over the rows."""
    n, k = x.shape
    et = np.empty((k, n))
    for a in range(k):
        m = mean[a]
        if angular[a]:
            for i in range(n):
                et[a, i] = _wrap(x[i, a] - m)
        else:
            for i in range(n):
                et[a, i] = x[i, a] - m
    return et


@njit(cache=True, fastmath={"reassoc", "contract"})
def weighted_mean_cov(
    x: NDArray[np.float64], w: NDArray[np.float64], angular: NDArray[np.bool_]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Weighted mean ``μ = Σ w_i x_i`` (circular, ``atan2(Σ w sin, Σ w cos)``, on the ``angular``
    columns) and covariance ``C = Σ w_i e_i e_iᵀ``, ``e_i = x_i ⊖ μ`` (angles wrapped), of rows
    ``x`` (N, k) with weights ``w`` (N,) summing to 1. ``C`` is exactly symmetric.

    Sums may be reassociated (vectorised): the result differs from the sequential sums by
    rounding only."""
    n, k = x.shape
    mean = np.zeros(k)
    for j in range(k):
        if angular[j]:
            mean[j] = _circular_mean(x, j, w)
        else:
            m = 0.0
            for i in range(n):
                m += w[i] * x[i, j]
            mean[j] = m
    et = _residuals_t(x, mean, angular)
    cov = np.empty((k, k))
    we = np.empty(n)
    for a in range(k):
        for i in range(n):
            we[i] = w[i] * et[a, i]
        for b in range(a, k):
            acc = 0.0
            for i in range(n):
                acc += we[i] * et[b, i]
            cov[a, b] = acc
            cov[b, a] = acc
    return mean, cov


@njit(cache=True)
def field_log_density_sum(
    pose: NDArray[np.float64], pts: NDArray[np.float64], patches: NDArray[np.float32],
    flat: NDArray[np.float32], origin_x: float, origin_y: float, inv_h: float, nx: int, ny: int,
    nearest: bool,
) -> NDArray[np.float64]:
    """``Σ_m log p(g_m)`` for every pose ``(x, y, ψ)`` row of ``pose`` (N, ≥3): the echo points
    ``pts`` (M, 2, body frame, m) in grid coordinates ``g = (R(ψ) p + t − origin) / h``, clipped
    to the grid (whose outer rings hold the floor), read from the nearest node (``flat``, node
    ``i·ny + j``) or from the cell's bilinear patch ``a + b f_y + c f_x + d f_x f_y``
    (``patches``, cell ``i·(ny − 1) + j``). ``−inf`` for a pose that is not finite.
    """
    n, m = pose.shape[0], pts.shape[0]
    out = np.empty(n)
    shift = 0.5 if nearest else 0.0
    hi_x, hi_y = nx - 1.001, ny - 1.001
    # Far-off (finite) points and poses are clipped (±1e5 m, ±1e6 cells): they read the floor.
    px = np.minimum(np.maximum(pts[:, 0], -1e5), 1e5)
    py = np.minimum(np.maximum(pts[:, 1], -1e5), 1e5)
    for i in range(n):
        x, y, yaw = pose[i, 0], pose[i, 1], pose[i, 2]
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(yaw)):
            out[i] = -math.inf
            continue
        c, s = math.cos(yaw) * inv_h, math.sin(yaw) * inv_h
        ox = min(max((x - origin_x) * inv_h + shift, -1e6), 1e6)
        oy = min(max((y - origin_y) * inv_h + shift, -1e6), 1e6)
        total = 0.0
        for q in range(m):
            gx = min(max(c * px[q] - s * py[q] + ox, 0.0), hi_x)
            gy = min(max(s * px[q] + c * py[q] + oy, 0.0), hi_y)
            ix, iy = int(gx), int(gy)  # ≥ 0: floor
            if nearest:
                total += flat[ix * ny + iy]
            else:
                fx, fy = gx - ix, gy - iy
                k = ix * (ny - 1) + iy
                total += (patches[k, 0] + patches[k, 1] * fy + patches[k, 2] * fx
                          + patches[k, 3] * (fx * fy))
        out[i] = total
    return out


@njit(cache=True)
def bilinear_at(grid: NDArray[np.float64], ox: float, oy: float, h: float, outside: float,
                px: NDArray[np.float64], py: NDArray[np.float64]) -> NDArray[np.float64]:
    """Bilinear interpolation of ``grid`` (nodes at ``(ox + i h, oy + j h)``) at the points
    ``(px, py)``; ``outside`` off the grid (or for NaN). The arithmetic, in its order, of
    ``LikelihoodField._bilinear`` in NumPy: the same values, without its temporaries."""
    nx, ny = grid.shape
    out = np.empty(len(px))
    for k in range(len(px)):
        gx = (px[k] - ox) / h
        gy = (py[k] - oy) / h
        if not (gx >= 0 and gx <= nx - 1 and gy >= 0 and gy <= ny - 1):
            out[k] = outside
            continue
        i, j = min(int(gx), nx - 2), min(int(gy), ny - 2)
        fx, fy = gx - i, gy - j
        out[k] = (1 - fx) * ((1 - fy) * grid[i, j] + fy * grid[i, j + 1]) + fx * (
            (1 - fy) * grid[i + 1, j] + fy * grid[i + 1, j + 1])
    return out


@njit(cache=True)
def _cholesky_ok(A: NDArray[np.float64]) -> bool:
    """Whether the symmetric ``A`` is positive definite (and finite): Cholesky without storing
    the factor beyond a scratch copy; NaN and inf fail."""
    n = A.shape[0]
    Lf = np.zeros((n, n))
    for j in range(n):
        d = A[j, j]
        for q in range(j):
            d -= Lf[j, q] * Lf[j, q]
        if not d > 0.0 or not math.isfinite(d):
            return False
        d = math.sqrt(d)
        Lf[j, j] = d
        for i in range(j + 1, n):
            v = A[i, j]
            for q in range(j):
                v -= Lf[i, q] * Lf[j, q]
            Lf[i, j] = v / d
    return True


@njit(cache=True)
def ekf_accept(x: NDArray[np.float64], P: NDArray[np.float64], wrap_idx: NDArray[np.int64],
               q_min_eig: float) -> tuple[bool, NDArray[np.float64], NDArray[np.float64]]:
    """``(ok, x', P')``: ``x`` with the ``wrap_idx`` angles wrapped, ``P' = (P + Pᵀ)/2``; ok when
    both are finite and ``P'`` is positive definite.

    ``q_min_eig``: smallest eigenvalue of a ``Q`` just added to a positive semi-definite
    ``F P Fᵀ`` (a predict), whose rounding is of order ``n·ε·tr(P)``: when it exceeds
    ``1e-9·tr(P')`` the sum is positive definite and the Cholesky test is skipped; ``−inf``
    always tests.
    """
    xo, Po = x.copy(), P.copy()
    return _accept_in_place(xo, Po, wrap_idx, q_min_eig), xo, Po


@njit(cache=True)
def _accept_in_place(x: NDArray[np.float64], P: NDArray[np.float64], wrap_idx: NDArray[np.int64],
                     q_min_eig: float) -> bool:
    """:func:`ekf_accept` in place: ``x``'s angles wrapped, ``P`` symmetrised; the verdict."""
    n = len(x)
    for i in wrap_idx:
        x[i] = _wrap(x[i])
    ok = True
    tr = 0.0
    for i in range(n):
        ok &= math.isfinite(x[i])
        for j in range(i):
            v = 0.5 * (P[i, j] + P[j, i])
            ok &= math.isfinite(v)
            P[i, j] = P[j, i] = v
        ok &= math.isfinite(P[i, i])
        tr += P[i, i]
    if ok and not q_min_eig > 1e-9 * tr:
        ok = _cholesky_ok(P)
    return ok


@njit(cache=True)
def _spd_inverse(S: NDArray[np.float64]) -> tuple[bool, NDArray[np.float64]]:
    """``(ok, S⁻¹)`` of a symmetric ``S`` by Gauss–Jordan without pivoting (stable for SPD: every
    pivot is a Schur complement's diagonal, positive exactly when ``S`` is positive definite);
    ok false when a pivot is not positive and finite."""
    n = S.shape[0]
    A = S.copy()
    inv = np.eye(n)
    for j in range(n):
        d = A[j, j]
        if not d > 0.0 or not math.isfinite(d):
            return False, inv
        for q in range(n):
            A[j, q] /= d
            inv[j, q] /= d
        for i in range(n):
            if i != j:
                f = A[i, j]
                for q in range(n):
                    A[i, q] -= f * A[j, q]
                    inv[i, q] -= f * inv[j, q]
    return True, inv


@njit(cache=True)
def ekf_update(
    x: NDArray[np.float64], P: NDArray[np.float64], H: NDArray[np.float64],
    z: NDArray[np.float64], z_hat: NDArray[np.float64], z_wrap_idx: NDArray[np.int64],
    R: NDArray[np.float64], gate: float, wrap_idx: NDArray[np.int64],
) -> tuple[int, float, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64],
           NDArray[np.float64]]:
    """One gated EKF update of ``z`` predicted as ``ẑ = h(x)`` with ``H = ∂h/∂x`` (k, n)::

        y = z − ẑ (the ``z_wrap_idx`` components wrapped to (−π, π])
        S = H P Hᵀ + R (symmetrised),  NIS = yᵀ S⁻¹ y
        K = P Hᵀ S⁻¹,  x' = x + K y,  P' = (I − KH) P (I − KH)ᵀ + K R Kᵀ   (Joseph form)

    then ``P'`` symmetrised and the ``wrap_idx`` angles of ``x'`` wrapped. Returns
    ``(status, NIS, y, S, x', P')``: status 0 applied; not applied: 1 ``y`` or ``R`` not
    finite, 2 ``R`` not symmetric (within 1e-9 of its trace) or not positive definite, 3 ``S``
    not SPD, 4 NIS above ``gate``, 5 a result not finite or ``P'`` not SPD.
    """
    k = len(z)
    y = z - z_hat
    for i in z_wrap_idx:
        y[i] = _wrap(y[i])
    S = np.full((k, k), math.nan)
    finite = True
    tr = 0.0
    for i in range(k):
        finite &= math.isfinite(y[i])
        tr += R[i, i]
        for j in range(k):
            finite &= math.isfinite(R[i, j])
    if not finite:
        return 1, math.nan, y, S, x, P
    for i in range(k):
        for j in range(i):
            if abs(R[i, j] - R[j, i]) > 1e-9 * tr:
                return 2, math.nan, y, S, x, P
    if not _cholesky_ok(R):
        return 2, math.nan, y, S, x, P
    n = len(x)
    PHt = np.zeros((n, k))  # P Hᵀ
    for i in range(n):
        for j in range(n):
            p = P[i, j]
            for a in range(k):
                PHt[i, a] += p * H[a, j]
    S = R.copy()  # H P Hᵀ + R, symmetrised
    for a in range(k):
        for i in range(n):
            h = H[a, i]
            for b in range(k):
                S[a, b] += h * PHt[i, b]
    for a in range(k):
        for b in range(a):
            S[a, b] = S[b, a] = 0.5 * (S[a, b] + S[b, a])
    ok, Si = _spd_inverse(S)
    if not ok:
        return 3, math.nan, y, S, x, P
    nis = 0.0
    for a in range(k):
        for b in range(k):
            nis += y[a] * Si[a, b] * y[b]
    if not math.isfinite(nis):
        return 3, nis, y, S, x, P
    if nis > gate:
        return 4, nis, y, S, x, P
    K = np.zeros((n, k))  # P Hᵀ S⁻¹
    for i in range(n):
        for a in range(k):
            for b in range(k):
                K[i, a] += PHt[i, b] * Si[b, a]
    x_new = x.copy()
    for i in range(n):
        for a in range(k):
            x_new[i] += K[i, a] * y[a]
    # Joseph form: A = (I − KH) P = P − K (PHᵀ)ᵀ, P' = A − (A Hᵀ) Kᵀ + (K R) Kᵀ.
    A = P.copy()
    for i in range(n):
        for j in range(n):
            for a in range(k):
                A[i, j] -= K[i, a] * PHt[j, a]
    G = np.zeros((n, k))  # K R − A Hᵀ
    for i in range(n):
        for a in range(k):
            for b in range(k):
                G[i, a] += K[i, b] * R[b, a]
            for j in range(n):
                G[i, a] -= A[i, j] * H[a, j]
    for i in range(n):
        for j in range(n):
            for a in range(k):
                A[i, j] += G[i, a] * K[j, a]
    ok = _accept_in_place(x_new, A, wrap_idx, -math.inf)
    return (0 if ok else 5), nis, y, S, x_new, A


@njit(cache=True, fastmath={"reassoc", "contract"})
def gaussian_log_density(x: NDArray[np.float64], mean: NDArray[np.float64],
                         icov: NDArray[np.float64], angular: NDArray[np.bool_]
                         ) -> NDArray[np.float64]:
    """``−½ eᵢᵀ C⁻¹ eᵢ``, ``eᵢ = xᵢ ⊖ μ`` (the ``angular`` columns wrapped), per row of ``x``
    (N, k): an unnormalised Gaussian log-density (``icov`` = C⁻¹, symmetric; its upper triangle
    is read). Column by column, so that the sums over the rows vectorise."""
    n, k = x.shape
    et = _residuals_t(x, mean, angular)
    out = np.zeros(n)
    for a in range(k):
        c = 0.5 * icov[a, a]
        for i in range(n):
            out[i] -= c * et[a, i] * et[a, i]
        for b in range(a + 1, k):
            c = icov[a, b]
            for i in range(n):
                out[i] -= c * et[a, i] * et[b, i]
    return out


@njit(cache=True)
def mean_pose(x: NDArray[np.float64], w: NDArray[np.float64]) -> NDArray[np.float64]:
    """Weighted mean ``(x, y, ψ)`` of the rows ``(x, y, ψ, …)`` of ``x``, the yaw circular
    (``atan2(Σ w sin ψ, Σ w cos ψ)``); weights ``w`` summing to 1."""
    mx = my = 0.0
    for i in range(x.shape[0]):
        mx += w[i] * x[i, 0]
        my += w[i] * x[i, 1]
    return np.array([mx, my, _circular_mean(x, 2, w)])


@njit(cache=True)
def perturb(x: NDArray[np.float64], z: NDArray[np.float64], L: NDArray[np.float64],
            wrap_idx: NDArray[np.int64]) -> NDArray[np.float64]:
    """``x + z Lᵀ`` (rows ``x`` (N, n), standard normals ``z`` (N, k), ``L`` (n, k)) with the
    ``wrap_idx`` columns wrapped to (−π, π]: a draw from ``N(x_i, L Lᵀ)`` for every row. Only
    ``L``'s non-zero entries are multiplied (a block-diagonal process noise has 10 of 72); each
    row's sum runs in column order, as the dense product's would."""
    n, d = x.shape
    k = z.shape[1]
    if z.shape[0] != n or L.shape[0] != d or L.shape[1] != k:
        raise ValueError("perturb: z must be (N, k) and L (n, k) for x (N, n)")
    start = np.zeros(d + 1, np.int64)  # L's non-zeros by row (CSR)
    cols = np.empty(d * k, np.int64)
    vals = np.empty(d * k)
    for j in range(d):
        start[j + 1] = start[j]
        for q in range(k):
            if L[j, q] != 0.0:
                cols[start[j + 1]], vals[start[j + 1]] = q, L[j, q]
                start[j + 1] += 1
    out = x.copy()
    acc = np.empty(n)
    for j in range(d):  # column by column: the loops over the rows vectorise
        if start[j] == start[j + 1]:
            continue
        acc[:] = 0.0
        for t in range(start[j], start[j + 1]):
            v, q = vals[t], cols[t]
            for i in range(n):
                acc[i] += v * z[i, q]
        for i in range(n):
            out[i, j] += acc[i]
    for j in wrap_idx:
        for i in range(n):
            out[i, j] = _wrap(out[i, j])
    return out
