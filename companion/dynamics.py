"""Discrete quadrotor model of the planner (paper eq. 1-5) and its analytic Jacobians.

State x = [r (3), v (3), q (4, scalar first, body -> world), omega (3, body)] in the ENU
world frame (z up), SI units; control u = rotor thrusts T1..T4 in N.

Continuous model (eq. 1), with the mixer of eq. 2 (yaw row corrected, see DESIGN.md):

    r' = v
    v' = g + R(q) e3 f / m,               f = T1 + T2 + T3 + T4
    q' = 1/2 Omega(omega) q                (= 1/2 q (x) [0, omega])
    J omega' = tau - omega x J omega,     tau = M u

Discretisation (eq. 5): explicit Euler with step dt = 0.1 s, as the reference
implementation does, followed by renormalising q. Euler alone lets |q| drift by up to
0.5 in aggressive plans; renormalising keeps R(q) a rotation, and the Jacobians below
include the derivative of the renormalisation so that they are exact for this map.

Everything here is pure: arrays in, arrays out. `jacobians` is vectorised over the
horizon; `rollout` is the hot loop of the planner's line search and runs on Python
floats, which is several times faster than numpy for 13-vectors.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

NX = 13  # state dimension
NU = 4  # control dimension
IDX_R = slice(0, 3)
IDX_V = slice(3, 6)
IDX_Q = slice(6, 10)
IDX_W = slice(10, 13)


@dataclass(frozen=True)
class VehicleParams:
    """Vehicle constants (DESIGN.md defaults). Units: kg, m, kg m^2, N, s."""

    mass_kg: float = 1.0
    inertia_kg_m2: tuple[float, float, float] = (1.0, 1.0, 1.0)  # diagonal of J
    arm_length_m: float = 1.0  # l in eq. 2 (rotor-to-rotor distance across)
    yaw_coeff_m: float = 0.02  # kappa in eq. 2: yaw torque per N of thrust
    gravity_m_s2: float = 9.81
    thrust_min_n: float = 0.0  # per rotor
    thrust_max_n: float = 10.0  # per rotor
    dt_s: float = 0.1  # Delta of eq. 5

    def __post_init__(self) -> None:
        values = [self.mass_kg, *self.inertia_kg_m2, self.arm_length_m, self.yaw_coeff_m,
                  self.gravity_m_s2, self.thrust_min_n, self.thrust_max_n, self.dt_s]
        if not all(math.isfinite(v) for v in values):
            raise ValueError("VehicleParams: every parameter must be finite")
        if self.mass_kg <= 0 or min(self.inertia_kg_m2) <= 0 or self.dt_s <= 0:
            raise ValueError("VehicleParams: mass, inertia and dt_s must be positive")
        if not 0 <= self.thrust_min_n < self.thrust_max_n:
            raise ValueError("VehicleParams: need 0 <= thrust_min_n < thrust_max_n")

    @property
    def hover_thrust_n(self) -> float:
        """Per-rotor thrust that holds a level hover."""
        return self.mass_kg * self.gravity_m_s2 / 4.0


def mixer(params: VehicleParams) -> np.ndarray:
    """Map rotor thrusts to [f, tau_x, tau_y, tau_z] (eq. 2, yaw row alternating)."""
    half = params.arm_length_m / 2.0
    k = params.yaw_coeff_m
    return np.array([
        [1.0, 1.0, 1.0, 1.0],
        [0.0, -half, 0.0, half],
        [-half, 0.0, half, 0.0],
        [k, -k, k, -k],
    ])


def rotation_matrix(q: np.ndarray) -> np.ndarray:
    """R(q) for unit quaternions q = [w, x, y, z] (body -> world); q may be (..., 4)."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def hover_state(pos_enu_m) -> np.ndarray:
    """A state at rest, level, at the given position."""
    x = np.zeros(NX)
    x[IDX_R] = pos_enu_m
    x[6] = 1.0
    return x


def step(x: np.ndarray, u: np.ndarray, params: VehicleParams) -> np.ndarray:
    """One Euler step of eq. 5 with quaternion renormalisation; x (..., 13), u (..., 4)."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    dt = params.dt_s
    r, v, q, om = x[..., IDX_R], x[..., IDX_V], x[..., IDX_Q], x[..., IDX_W]
    wrench = u @ mixer(params).T
    f, tau = wrench[..., 0], wrench[..., 1:]
    inertia = np.asarray(params.inertia_kg_m2)
    acc = rotation_matrix(q)[..., :, 2] * (f / params.mass_kg)[..., None]
    acc[..., 2] -= params.gravity_m_s2
    qdot = 0.5 * np.einsum("...ij,...j->...i", _omega_matrix(om), q)
    omdot = (tau - np.cross(om, inertia * om)) / inertia
    q_new = q + dt * qdot
    q_new = q_new / np.linalg.norm(q_new, axis=-1, keepdims=True)
    return np.concatenate([r + dt * v, v + dt * acc, q_new, om + dt * omdot], axis=-1)


def rollout(x0: np.ndarray, u_seq: np.ndarray, params: VehicleParams) -> np.ndarray:
    """States x_0..x_N from x_0 and N controls (eq. 5); returns (N+1, 13).

    Plain-float loop: the same arithmetic as `step`, about 5x faster for 13-vectors.
    """
    return rollout_tracking(x0, u_seq, None, None, params)[0]


def rollout_tracking(x0: np.ndarray, u_ref: np.ndarray, x_ref: np.ndarray | None,
                     gains: np.ndarray | None, params: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """Roll eq. 5 out under u_t = clip(u_ref_t + K_t (x_t - x_ref_t)) ; returns (x, u).

    With `gains` None this is the open-loop rollout of u_ref (clipped to the thrust
    bounds only if gains are given). The planner's line search uses the feedback form
    so that a step follows the QP's predicted states instead of drifting open loop.
    """
    dt, m, g = params.dt_s, params.mass_kg, params.gravity_m_s2
    jx, jy, jz = params.inertia_kg_m2
    half, k = params.arm_length_m / 2.0, params.yaw_coeff_m
    lo, hi = params.thrust_min_n, params.thrust_max_n
    rx, ry, rz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz = (float(c) for c in x0)
    state = [rx, ry, rz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz]
    out = [state]
    u_ref = np.asarray(u_ref, dtype=float)
    if gains is not None:
        k_list, xr_list = gains.tolist(), np.asarray(x_ref, dtype=float).tolist()
    u_out = []
    for t, (t1, t2, t3, t4) in enumerate(u_ref.tolist()):
        if gains is not None:
            err = [a - b for a, b in zip(state, xr_list[t])]
            kt = k_list[t]
            t1 = min(hi, max(lo, t1 + sum(a * b for a, b in zip(kt[0], err))))
            t2 = min(hi, max(lo, t2 + sum(a * b for a, b in zip(kt[1], err))))
            t3 = min(hi, max(lo, t3 + sum(a * b for a, b in zip(kt[2], err))))
            t4 = min(hi, max(lo, t4 + sum(a * b for a, b in zip(kt[3], err))))
            u_out.append((t1, t2, t3, t4))
        f = (t1 + t2 + t3 + t4) / m
        tx, ty, tz = half * (t4 - t2), half * (t3 - t1), k * (t1 - t2 + t3 - t4)
        ax = 2 * (qx * qz + qw * qy) * f
        ay = 2 * (qy * qz - qw * qx) * f
        az = (1 - 2 * (qx * qx + qy * qy)) * f - g
        dqw = 0.5 * (-wx * qx - wy * qy - wz * qz)
        dqx = 0.5 * (wx * qw + wz * qy - wy * qz)
        dqy = 0.5 * (wy * qw - wz * qx + wx * qz)
        dqz = 0.5 * (wz * qw + wy * qx - wx * qy)
        dwx = (tx - (wy * jz * wz - wz * jy * wy)) / jx
        dwy = (ty - (wz * jx * wx - wx * jz * wz)) / jy
        dwz = (tz - (wx * jy * wy - wy * jx * wx)) / jz
        rx, ry, rz = rx + dt * vx, ry + dt * vy, rz + dt * vz
        vx, vy, vz = vx + dt * ax, vy + dt * ay, vz + dt * az
        qw, qx, qy, qz = qw + dt * dqw, qx + dt * dqx, qy + dt * dqy, qz + dt * dqz
        n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
        wx, wy, wz = wx + dt * dwx, wy + dt * dwy, wz + dt * dwz
        state = [rx, ry, rz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz]
        out.append(state)
    return np.array(out), (np.array(u_out) if gains is not None else u_ref)


def _omega_matrix(om: np.ndarray) -> np.ndarray:
    """Omega(omega) of eq. 1 such that Omega(omega) q = q (x) [0, omega]; (..., 4, 4)."""
    wx, wy, wz = np.moveaxis(om, -1, 0)
    zero = np.zeros_like(wx)
    return np.stack([
        np.stack([zero, -wx, -wy, -wz], -1),
        np.stack([wx, zero, wz, -wy], -1),
        np.stack([wy, -wz, zero, wx], -1),
        np.stack([wz, wy, -wx, zero], -1),
    ], -2)


def _xi_matrix(q: np.ndarray) -> np.ndarray:
    """d(Omega(omega) q)/d omega, (..., 4, 3)."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([-x, -y, -z], -1),
        np.stack([w, -z, y], -1),
        np.stack([z, w, -x], -1),
        np.stack([-y, x, w], -1),
    ], -2)


def jacobians(x: np.ndarray, u: np.ndarray, params: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """A_t = d step / d x and B_t = d step / d u for every (x_t, u_t); (N, 13, 13), (N, 13, 4)."""
    x = np.atleast_2d(np.asarray(x, dtype=float))
    u = np.atleast_2d(np.asarray(u, dtype=float))
    n = x.shape[0]
    dt, m = params.dt_s, params.mass_kg
    inertia = np.asarray(params.inertia_kg_m2)
    q, om = x[:, IDX_Q], x[:, IDX_W]
    w, qx, qy, qz = q.T
    f = u.sum(axis=1)
    eye4 = np.eye(4)

    a = np.zeros((n, NX, NX))
    a[:, range(NX), range(NX)] = 1.0
    a[:, 0, 3] = a[:, 1, 4] = a[:, 2, 5] = dt
    # d acc / d q: derivative of R(q) e3 * f / m
    dcol = np.stack([
        np.stack([2 * qy, 2 * qz, 2 * w, 2 * qx], -1),
        np.stack([-2 * qx, -2 * w, 2 * qz, 2 * qy], -1),
        np.stack([np.zeros(n), -4 * qx, -4 * qy, np.zeros(n)], -1),
    ], -2)
    a[:, IDX_V, IDX_Q] = dt * dcol * (f / m)[:, None, None]
    # quaternion with renormalisation: q+ = q~ / |q~|, q~ = q + dt/2 Omega(om) q
    q_tilde = q + 0.5 * dt * np.einsum("nij,nj->ni", _omega_matrix(om), q)
    norm = np.linalg.norm(q_tilde, axis=1)
    q_next = q_tilde / norm[:, None]
    proj = (eye4 - np.einsum("ni,nj->nij", q_next, q_next)) / norm[:, None, None]
    a[:, IDX_Q, IDX_Q] = proj @ (eye4 + 0.5 * dt * _omega_matrix(om))
    a[:, IDX_Q, IDX_W] = proj @ (0.5 * dt * _xi_matrix(q))
    # d omega' / d omega = -J^-1 ([om]x J - [J om]x)
    jw = inertia * om
    d_gyro = _skew(om) * inertia[None, None, :] - _skew(jw)
    a[:, IDX_W, IDX_W] += -dt * d_gyro / inertia[None, :, None]

    b = np.zeros((n, NX, NU))
    thrust_dir = rotation_matrix(q)[:, :, 2]
    b[:, IDX_V, :] = dt * thrust_dir[:, :, None] / m
    b[:, IDX_W, :] = dt * (mixer(params)[1:] / inertia[:, None])[None]
    return a, b


def _skew(v: np.ndarray) -> np.ndarray:
    """[v]x for (..., 3) vectors; (..., 3, 3)."""
    x, y, z = np.moveaxis(v, -1, 0)
    zero = np.zeros_like(x)
    return np.stack([
        np.stack([zero, -z, y], -1),
        np.stack([z, zero, -x], -1),
        np.stack([-y, x, zero], -1),
    ], -2)


# Structural sparsity of A_t and B_t (entries that can be non-zero for some x, u).
A_PATTERN = np.zeros((NX, NX), dtype=bool)
A_PATTERN[range(NX), range(NX)] = True
A_PATTERN[0, 3] = A_PATTERN[1, 4] = A_PATTERN[2, 5] = True
A_PATTERN[IDX_V, IDX_Q] = True
A_PATTERN[IDX_Q, IDX_Q] = True
A_PATTERN[IDX_Q, IDX_W] = True
A_PATTERN[IDX_W, IDX_W] = True
B_PATTERN = np.zeros((NX, NU), dtype=bool)
B_PATTERN[IDX_V, :] = True
B_PATTERN[IDX_W, :] = True
