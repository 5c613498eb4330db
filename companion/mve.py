"""Maximum-volume inscribed ellipsoid of a polytope {theta : H theta <= b} (paper III, ref. [8]).

The ellipsoid is {E w + d : |w| <= 1} with E symmetric positive definite; it is the solution of

    max  log det E   s.t.  |E h_i| + h_i^T d <= b_i   for every row i,

solved here in numpy by a barrier method: for t = t0, 10 t0, ... minimise
    -t log det E - sum_i log(b_i - h_i^T d - |E h_i|)
by damped Newton steps in (d, vech E), warm-started along the path. E enters every
constraint linearly (E h_i = M_i vech E), so gradients and Hessians are exact and cheap.
The duality gap after the last stage is at most m / t (m rows); the centre d is the
cutting-plane learner's next theta and det E gives the volume (the learner's uncertainty).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.optimize


class MVEError(RuntimeError):
    """The polytope is empty or degenerate, or Newton's method failed."""


@dataclass(frozen=True)
class Ellipsoid:
    """{E w + d : |w| <= 1}."""

    centre: np.ndarray  # d
    shape: np.ndarray  # E (symmetric positive definite)
    newton_steps: int = 0

    @property
    def volume(self) -> float:
        """Volume: det E times the volume of the unit ball of this dimension."""
        n = len(self.centre)
        unit_ball = math.pi ** (n / 2) / math.gamma(n / 2 + 1)
        return float(np.linalg.det(self.shape) * unit_ball)

    @property
    def log_volume(self) -> float:
        """log of `volume` (finite for very thin ellipsoids too)."""
        n = len(self.centre)
        sign, logdet = np.linalg.slogdet(self.shape)
        return float(logdet + n / 2 * math.log(math.pi) - math.lgamma(n / 2 + 1))


def chebyshev_centre(h: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius of the largest ball in {H theta <= b} (an LP; radius <= 0 if empty)."""
    norms = np.linalg.norm(h, axis=1)
    n = h.shape[1]
    res = scipy.optimize.linprog(
        c=np.r_[np.zeros(n), -1.0], A_ub=np.c_[h, norms], b_ub=b,
        bounds=[(None, None)] * n + [(None, None)], method="highs")
    if res.status != 0:
        return np.full(n, np.nan), -math.inf
    return res.x[:n], float(res.x[n])


class _Basis:
    """vech <-> symmetric matrix, and the linear maps M_i with E h_i = M_i vech(E)."""

    def __init__(self, n: int):
        self.n = n
        self.rows, self.cols = np.triu_indices(n)
        self.p = len(self.rows)
        self.diag = self.rows == self.cols
        basis = np.zeros((self.p, n, n))
        basis[np.arange(self.p), self.rows, self.cols] = 1.0
        basis[np.arange(self.p), self.cols, self.rows] = 1.0
        self.basis = basis  # B_k, (p, n, n)

    def mat(self, e: np.ndarray) -> np.ndarray:
        m = np.zeros((self.n, self.n))
        m[self.rows, self.cols] = e
        m[self.cols, self.rows] = e
        return m

    def vech(self, m: np.ndarray) -> np.ndarray:
        return m[self.rows, self.cols].copy()

    def maps(self, h: np.ndarray) -> np.ndarray:
        """M_i for every row h_i: (m, n, p) with M_i[:, k] = B_k h_i."""
        return np.einsum("kab,ib->iak", self.basis, h)


_BASES: dict[int, _Basis] = {}


def mve(h: np.ndarray, b: np.ndarray, start: Ellipsoid | None = None, *, gap_tol: float = 1e-5,
        max_newton: int = 200) -> Ellipsoid:
    """Maximum-volume ellipsoid inscribed in {H theta <= b}.

    `start`, if given and strictly inside, is the warm start (e.g. the last ellipsoid
    shrunk into a new cut); otherwise a Chebyshev ball (one LP) is. MVEError if the
    polytope is empty or has no interior.
    """
    h = np.asarray(h, dtype=float)
    b = np.asarray(b, dtype=float)
    m, n = h.shape
    basis = _BASES.setdefault(n, _Basis(n))
    d, e = _strict_start(h, b, start, basis)
    maps = basis.maps(h)  # (m, n, p)
    mtm = np.einsum("iak,ial->ikl", maps, maps)  # (m, p, p)
    t = float(m)
    steps = 0
    while True:
        d, e, k = _centre(h, b, maps, mtm, basis, d, e, t, max_newton - steps)
        steps += k
        if m / t < gap_tol:
            break
        if steps >= max_newton:
            raise MVEError(f"maximum-volume ellipsoid: no convergence in {max_newton} Newton steps")
        t *= 50.0
    return Ellipsoid(centre=d, shape=basis.mat(e), newton_steps=steps)


def _strict_start(h, b, start, basis) -> tuple[np.ndarray, np.ndarray]:
    """A strictly feasible (d, vech E)."""
    norms = np.linalg.norm(h, axis=1)
    if start is not None:
        d, shape = np.asarray(start.centre, float), np.asarray(start.shape, float)
        # move the centre into the deepest point of the old ellipsoid w.r.t. violated rows
        slack = b - h @ d
        if np.any(slack <= 0):
            worst = int(np.argmin(slack / norms))
            w = shape @ h[worst]
            direction = -(shape @ w) / max(np.linalg.norm(w), 1e-300)
            d = d + 0.9 * direction
            slack = b - h @ d
        if np.all(slack > 0):
            scale = np.linalg.norm(h @ shape, axis=1)
            gamma = min(1.0, 0.5 * float(np.min(slack / np.maximum(scale, 1e-300))))
            if gamma > 1e-9:
                return d, basis.vech(gamma * shape)
    centre, radius = chebyshev_centre(h, b)
    if not radius > 1e-12:
        raise MVEError("the polytope is empty (or has no interior)")
    return centre, basis.vech(0.5 * radius * np.eye(len(centre)))


def _centre(h, b, maps, mtm, basis, d, e, t, budget) -> tuple[np.ndarray, np.ndarray, int]:
    """Newton's method on -t log det E - sum log s_i from a strictly feasible point."""
    n = len(d)
    p = basis.p
    f_val = _barrier(h, b, maps, basis, d, e, t)
    for k in range(1, budget + 1):
        emat = basis.mat(e)
        einv = np.linalg.inv(emat)
        w = np.einsum("iak,k->ia", maps, e)  # E h_i
        nw = np.linalg.norm(w, axis=1)
        s = b - h @ d - nw
        uvec = np.einsum("iak,ia->ik", maps, w) / nw[:, None]  # d|E h_i| / d vech E
        grad = np.empty(n + p)
        c_mats = np.einsum("ab,kbc->kac", einv, basis.basis)  # E^-1 B_k
        grad[n:] = -t * np.einsum("kaa->k", c_mats) + (uvec / s[:, None]).sum(0)
        grad[:n] = (h / s[:, None]).sum(0)
        jac = np.hstack([h, uvec]) / s[:, None]
        hess = jac.T @ jac
        hess[n:, n:] += t * np.einsum("kab,lba->kl", c_mats, c_mats)
        curv = (mtm - np.einsum("ik,il->ikl", uvec, uvec)) / (nw * s)[:, None, None]
        hess[n:, n:] += curv.sum(0)
        try:
            delta = -np.linalg.solve(hess, grad)
        except np.linalg.LinAlgError:
            raise MVEError("singular Newton system in the ellipsoid solver") from None
        decrement = float(-grad @ delta)
        if decrement < 1e-8:
            return d, e, k
        alpha = 1.0
        while alpha > 1e-12:
            d_new, e_new = d + alpha * delta[:n], e + alpha * delta[n:]
            f_new = _barrier(h, b, maps, basis, d_new, e_new, t)
            if f_new <= f_val - 0.25 * alpha * decrement:
                break
            alpha *= 0.5
        else:
            return d, e, k
        d, e, f_val = d_new, e_new, f_new
    return d, e, budget


def _barrier(h, b, maps, basis, d, e, t) -> float:
    """-t log det E - sum log s_i, +inf outside the domain."""
    try:
        chol = np.linalg.cholesky(basis.mat(e))
    except np.linalg.LinAlgError:
        return math.inf
    w = np.einsum("iak,k->ia", maps, e)
    s = b - h @ d - np.linalg.norm(w, axis=1)
    if np.any(s <= 0):
        return math.inf
    return float(-t * 2.0 * np.log(np.diag(chol)).sum() - np.log(s).sum())
