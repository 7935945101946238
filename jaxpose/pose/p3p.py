"""Perspective-3-point poses, batched in NumPy (RANSAC's minimal solver).

Grunert's method: with the depths s_k of the three points along their unit bearings f_k
and u = s_2 / s_1, v = s_3 / s_1, the law of cosines on the three sides of the landmark
triangle gives a quartic in v (coefficients as in Haralick et al., "Review and analysis of
solutions of the three point perspective pose estimation problem", IJCV 1994). It is solved
in closed form (Ferrari, in complex arithmetic so that no case analysis is needed, then
Newton-polished on the real line), which vectorises over any number of hypotheses (numpy's batched
companion-matrix eigenvalues took 2.4x as long on 20000 quartics, in the same run). Each real root
gives s_1, u and the camera-frame triangle; the pose is the rigid map of the body triangle
onto it (orthonormal frames built on both triangles).
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool, Float

_NEWTON_STEPS = 2
_SIDE_TOL = 1e-6
# A root counts as real when its imaginary part is below this times (1 + |root|); near a
# double root the pair's imaginary parts are ~sqrt(eps), and a spurious extra candidate only
# costs one more scored hypothesis.
_IMAG_TOL = 1e-4


def _cbrt(z: np.ndarray) -> np.ndarray:
    """A complex cube root (the principal one)."""
    return np.abs(z) ** (1 / 3) * np.exp(1j * np.angle(z) / 3)


def quartic_roots(coeffs: Float[np.ndarray, "*batch 5"]) -> tuple[Float[np.ndarray, "*batch 4"], Bool[np.ndarray, "*batch 4"]]:
    """Real roots of a4 x^4 + ... + a0 (coefficients highest first): (roots, real), roots
    NaN-free where ``real``. Ferrari's method on the depressed quartic, with the resolvent
    cubic's largest root (Cardano), then Newton steps on the original polynomial."""
    with np.errstate(all="ignore"):
        a4 = coeffs[..., 0]
        b, c, d, e = (coeffs[..., k] / a4 for k in range(1, 5))
        p = c - 3 * b * b / 8
        q = d - b * c / 2 + b**3 / 8
        r = e - b * d / 4 + b * b * c / 16 - 3 * b**4 / 256
        # Resolvent cubic m^3 + p m^2 + (p^2/4 - r) m - q^2/8 = 0, depressed by m = w - p/3.
        a1, a0 = p * p / 4 - r, -q * q / 8
        P = (a1 - p * p / 3).astype(complex)
        Q = (2 * p**3 / 27 - p * a1 / 3 + a0).astype(complex)
        sq = np.sqrt(Q * Q / 4 + P**3 / 27)
        inner = np.where(np.abs(-Q / 2 + sq) >= np.abs(-Q / 2 - sq), -Q / 2 + sq, -Q / 2 - sq)
        C = _cbrt(inner)
        xi = np.exp(2j * np.pi * np.arange(3) / 3)
        Ck = C[..., None] * xi
        safe = np.where(Ck == 0, 1.0, Ck)
        m = np.where(Ck == 0, 0.0, Ck - P[..., None] / (3 * safe)) - p[..., None] / 3
        m = np.take_along_axis(m, np.argmax(np.abs(m), -1)[..., None], -1)[..., 0]
        s = np.sqrt(2 * m)
        s_safe = np.where(s == 0, 1.0, s)
        roots = []
        for sign in (1.0, -1.0):
            inner2 = np.sqrt(-(2 * p + 2 * m + sign * 2 * q / s_safe))
            for sign2 in (1.0, -1.0):
                roots.append((sign * s + sign2 * inner2) / 2 - b / 4)
        z = np.stack(roots, -1)
        real = np.abs(z.imag) <= _IMAG_TOL * (1 + np.abs(z.real))
        x = z.real
        poly = coeffs[..., None, :]
        for _ in range(_NEWTON_STEPS):
            f = (((poly[..., 0] * x + poly[..., 1]) * x + poly[..., 2]) * x + poly[..., 3]) * x + poly[..., 4]
            df = ((4 * poly[..., 0] * x + 3 * poly[..., 1]) * x + 2 * poly[..., 2]) * x + poly[..., 3]
            step = np.where(np.isfinite(f / df), f / df, 0.0)
            x = x - step
        real &= np.isfinite(x)
        return np.where(real, x, 0.0), real


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (np.cross's axis handling costs more than the arithmetic)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def _frame(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Orthonormal frame (columns) of the triangle a, b, c: along a->b, in its plane, normal."""
    e1 = b - a
    n = _cross(e1, c - a)
    e1 = e1 / np.linalg.norm(e1, axis=-1, keepdims=True)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    return np.stack([e1, _cross(n, e1), n], -1)


def _sides(s, ca, cb, cg, a2, b2, c2):
    """The three law-of-cosines residuals (squared metres) of depths s (..., 3)."""
    s1, s2, s3 = s[..., 0], s[..., 1], s[..., 2]
    return np.stack(
        [s2 * s2 + s3 * s3 - 2 * s2 * s3 * ca - a2, s1 * s1 + s3 * s3 - 2 * s1 * s3 * cb - b2,
         s1 * s1 + s2 * s2 - 2 * s1 * s2 * cg - c2], -1
    )


def _polish_depths(s, ca, cb, cg, a2, b2, c2):
    """Newton steps on the three law-of-cosines equations in the depths (the quartic's
    root is only as accurate as its conditioning; this restores the triangle's sides)."""
    for _ in range(_NEWTON_STEPS):
        s1, s2, s3 = s[..., 0], s[..., 1], s[..., 2]
        g = _sides(s, ca, cb, cg, a2, b2, c2)
        # Jacobian rows (zero on the diagonal: equation k does not involve s_k).
        j12, j13 = 2 * (s2 - s3 * ca), 2 * (s3 - s2 * ca)
        j21, j23 = 2 * (s1 - s3 * cb), 2 * (s3 - s1 * cb)
        j31, j32 = 2 * (s1 - s2 * cg), 2 * (s2 - s1 * cg)
        zero = np.zeros_like(s1)
        J = np.stack([np.stack(r, -1) for r in ((zero, j12, j13), (j21, zero, j23), (j31, j32, zero))], -2)
        step = _solve3(J, -g)
        s = np.where(np.all(np.isfinite(step), -1, keepdims=True), s + step, s)
    return s


def _solve3(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with A x = b for batches of 3 x 3 systems, by Cramer's rule (elementwise: no
    per-matrix LAPACK call)."""
    c0, c1, c2 = A[..., :, 0], A[..., :, 1], A[..., :, 2]
    det = np.sum(c0 * _cross(c1, c2), -1)
    x = np.stack([np.sum(b * _cross(c1, c2), -1), np.sum(c0 * _cross(b, c2), -1), np.sum(c0 * _cross(c1, b), -1)], -1)
    return x / det[..., None]


def p3p(
    bearings: Float[np.ndarray, "*batch 3 3"], points3d: Float[np.ndarray, "*batch 3 3"]
) -> tuple[Float[np.ndarray, "*batch 4 3 3"], Float[np.ndarray, "*batch 4 3"], Bool[np.ndarray, "*batch 4"]]:
    """Up to four poses (R, t: camera point = R X + t) that map the three body points onto
    the three unit ``bearings`` (rows), each point in front of the camera; ``ok`` says which
    of the four slots hold a pose (the others are finite filler)."""
    f1, f2, f3 = (bearings[..., k, :] for k in range(3))
    X1, X2, X3 = (points3d[..., k, :] for k in range(3))
    a2, b2, c2 = (np.sum((u - w) ** 2, -1) for u, w in ((X2, X3), (X1, X3), (X1, X2)))
    ca, cb, cg = (np.sum(u * w, -1) for u, w in ((f2, f3), (f1, f3), (f1, f2)))
    with np.errstate(all="ignore"):
        p, q, k = (a2 - c2) / b2, (a2 + c2) / b2, c2 / b2
        coeffs = np.stack(
            [
                (p - 1) ** 2 - 4 * k * ca**2,
                4 * (p * (1 - p) * cb - (1 - q) * ca * cg + 2 * k * ca**2 * cb),
                2 * (p**2 - 1 + 2 * p**2 * cb**2 + 2 * (1 - k) * ca**2 - 4 * q * ca * cb * cg + 2 * (1 - a2 / b2) * cg**2),
                4 * (-p * (1 + p) * cb + 2 * (a2 / b2) * cg**2 * cb - (1 - q) * ca * cg),
                (1 + p) ** 2 - 4 * (a2 / b2) * cg**2,
            ],
            -1,
        )
        v, ok = quartic_roots(coeffs)
        ca, cb, cg, a2, b2, c2 = (x[..., None] for x in (ca, cb, cg, a2, b2, c2))
        s1_sq = b2 / (1 + v * v - 2 * v * cb)
        # u from side c (a quadratic), the root that satisfies side a.
        disc = np.sqrt(np.maximum(cg * cg - 1 + c2 / s1_sq, 0.0))
        u_pair = np.stack([cg + disc, cg - disc], -1)
        side_a = np.abs(u_pair**2 + v[..., None] ** 2 - 2 * u_pair * v[..., None] * ca[..., None] - (a2 / s1_sq)[..., None])
        u = np.take_along_axis(u_pair, np.argmin(np.where(np.isfinite(side_a), side_a, np.inf), -1)[..., None], -1)[..., 0]
        s1 = np.sqrt(s1_sq)
        depths = _polish_depths(np.stack([s1, u * s1, v * s1], -1), ca, cb, cg, a2, b2, c2)
        ok &= np.all(np.isfinite(depths) & (depths > 0), -1)
        # A root that did not converge to a solution (a spurious or lost near-double root)
        # leaves the triangle's sides off.
        side_error = np.max(np.abs(_sides(depths, ca, cb, cg, a2, b2, c2)), -1) / np.maximum(np.maximum(a2, b2), c2)
        ok &= side_error < _SIDE_TOL
        P = depths[..., None] * bearings[..., None, :, :]  # (*batch, 4, 3 points, 3)
        Fc = _frame(P[..., 0, :], P[..., 1, :], P[..., 2, :])
        Fw = _frame(X1, X2, X3)[..., None, :, :]
        R = np.sum(Fc[..., :, None, :] * Fw[..., None, :, :], -1)
        t = np.mean(P, -2) - np.sum(R * np.mean(points3d, -2)[..., None, None, :], -1)
        ok &= np.all(np.isfinite(R), (-1, -2)) & np.all(np.isfinite(t), -1)
    return np.where(ok[..., None, None], R, np.eye(3)), np.where(ok[..., None], t, 0.0), ok
