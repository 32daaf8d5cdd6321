"""A plain NumPy reference of the paper's distance MPC (SPEC §3) that shares no code with relaxmpc:
the predicted positions by cumulative sums of the held inputs, J, its gradient by the chain rule,
and the Hessian by central differences of that gradient. It reads only a problem's data fields."""

from __future__ import annotations

import numpy as np


def data(problem) -> dict:
    """The raw data of a distance problem (no relaxmpc evaluation is used)."""
    return dict(p0=np.asarray(problem.positions, float), u_prev=np.asarray(problem.previous_inputs, float),
                u_leader=np.asarray(problem.leader_inputs, float), edges=[tuple(e) for e in problem.edges],
                d=np.asarray(problem.desired_distances, float), q=float(problem.q), r=float(problem.r),
                Te=float(problem.sample_time), Np=int(problem.prediction_horizon), Nc=int(problem.control_horizon))


def positions(D: dict, U: np.ndarray) -> np.ndarray:
    """p(k), k = 1..Np, of every robot: the followers hold their last input beyond Nc."""
    Np, Nc, Te = D["Np"], D["Nc"], D["Te"]
    N = len(D["p0"])
    applied = np.array([U[min(k, Nc - 1)] for k in range(Np)])  # (Np, F, 2)
    P = np.empty((Np, N, 2))
    P[:, 0] = D["p0"][0] + Te * np.cumsum(D["u_leader"], axis=0)
    P[:, 1:] = D["p0"][1:][None] + Te * np.cumsum(applied, axis=0)
    return P


def objective(D: dict, z: np.ndarray) -> float:
    """J = q Σ_k Σ_e (d_e² - ||p_j(k) - p_i(k)||²)² + r Σ_k ||u(k) - u(k-1)||²."""
    N = len(D["p0"])
    U = np.asarray(z, float).reshape(D["Nc"], N - 1, 2)
    P = positions(D, U)
    J = 0.0
    for e, (i, j) in enumerate(D["edges"]):
        x = P[:, j] - P[:, i]
        J += D["q"] * np.sum((D["d"][e] ** 2 - np.sum(x * x, axis=1)) ** 2)
    before = np.concatenate([D["u_prev"][1:][None], U[:-1]], axis=0)
    return float(J + D["r"] * np.sum((U - before) ** 2))


def gradient(D: dict, z: np.ndarray) -> np.ndarray:
    """dJ/dz by the chain rule: dJ/dp(k) accumulated backwards through the cumulative sums."""
    Np, Nc, Te = D["Np"], D["Nc"], D["Te"]
    N = len(D["p0"])
    U = np.asarray(z, float).reshape(Nc, N - 1, 2)
    P = positions(D, U)
    dP = np.zeros_like(P)  # dJ/dp(k)
    for e, (i, j) in enumerate(D["edges"]):
        x = P[:, j] - P[:, i]
        res = D["d"][e] ** 2 - np.sum(x * x, axis=1)
        dx = -4.0 * D["q"] * res[:, None] * x
        dP[:, j] += dx
        dP[:, i] -= dx
    suffix = np.cumsum(dP[::-1, 1:], axis=0)[::-1]  # Σ_{s>=k} dJ/dp(s): p(s) holds Te u(applied(k)) for s >= k
    dU = np.zeros_like(U)
    for k in range(Np):
        dU[min(k, Nc - 1)] += Te * suffix[k]
    before = np.concatenate([D["u_prev"][1:][None], U[:-1]], axis=0)
    inc = U - before
    dU += 2.0 * D["r"] * inc
    dU[:-1] -= 2.0 * D["r"] * inc[1:]
    return dU.reshape(-1)


def hessian(D: dict, z: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """∇²J by central differences of :func:`gradient`."""
    n = len(z)
    H = np.empty((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        H[:, i] = (gradient(D, z + e) - gradient(D, z - e)) / (2 * h)
    return 0.5 * (H + H.T)


def finite_gradient(f, z: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Central differences of a scalar function."""
    out = np.empty(len(z))
    for i in range(len(z)):
        e = np.zeros(len(z))
        e[i] = h
        out[i] = (f(z + e) - f(z - e)) / (2 * h)
    return out
