"""The Frey et al. Table 1 problem of ``benchmarks/frey.py``: its data, the polished reference, the solver record.

Split from ``frey.py`` (which runs the solvers side by side): the bounded LQR (batch 128, N = 20,
nx = 8, nu = 4, theta = (A, B, b, H), 248 parameters in acados' p_global order), its draws, the
cvxpy + Clarabel reference polished on its active set, and the small records every solver returns.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

NX, NU, N, BATCH = 8, 4, 20, 128
NZ = NX + NU
NP = NX * NX + NX * NU + NX + NZ * NZ  # 248
TOL = 1e-6  # the paper's solver tolerance (mpc.pytorch, cvxpygen)
DT = torch.float64


# --------------------------------------------------------------------------- problem
@dataclass
class Problem:
    umax: float
    A: np.ndarray
    B: np.ndarray
    b: np.ndarray
    H: np.ndarray
    x0: np.ndarray  # (128, 8)

    @property
    def theta(self) -> np.ndarray:
        """The 248 parameters in acados' p_global order."""
        return np.concatenate([self.A.flatten("F"), self.B.flatten("F"), self.b, self.H.flatten("F")])


def problems(umaxes: list[float], draws: str) -> list[Problem]:
    out = []
    if draws == "main":
        np.random.seed(42)
    for umax in umaxes:
        if draws == "test":
            np.random.seed(42)
            A = np.eye(NX) + 0.2 * np.random.randn(NX, NX)
            B = np.random.randn(NX, NU)
            b = np.random.randn(NX)
            x0 = np.random.randn(BATCH, NX)
        else:
            x0 = np.random.randn(BATCH, NX)
            A = np.eye(NX) + 0.2 * np.random.randn(NX, NX)
            B = np.random.randn(NX, NU)
            b = np.random.randn(NX)
        out.append(Problem(umax, A, B, b, np.eye(NZ), x0))
    return out


def split_theta(theta: torch.Tensor):
    """theta (..., 248) in p_global order -> A (.., 8, 8), B (.., 8, 4), b (.., 8), H (.., 12, 12)."""
    lead = theta.shape[:-1]
    i = 0
    A = theta[..., i : i + NX * NX].reshape(*lead, NX, NX).transpose(-1, -2)
    i += NX * NX
    B = theta[..., i : i + NX * NU].reshape(*lead, NU, NX).transpose(-1, -2)
    i += NX * NU
    b = theta[..., i : i + NX]
    i += NX
    H = theta[..., i:].reshape(*lead, NZ, NZ).transpose(-1, -2)
    return A, B, b, H


def flat_grad(gA, gB, gb, gH) -> np.ndarray:
    return np.concatenate([gA.flatten("F"), gB.flatten("F"), gb, gH.flatten("F")])


class Failure(Exception):
    """A solver did not solve every row (the message says which and why)."""


@dataclass
class Result:
    u0: np.ndarray | None  # (128, 4)
    grad: np.ndarray | None  # (248,), or (144,) for theta = H only
    note: str = ""


# --------------------------------------------------------------------------- reference
def reference(p: Problem) -> tuple[np.ndarray, np.ndarray, str]:
    """cvxpy + Clarabel per row, polished on its active set; exact adjoint by autograd."""
    import cvxpy as cp

    x = cp.Variable((N + 1, NX))
    u = cp.Variable((N, NU))
    s = cp.Parameter(NX)
    cons = [x[0] == s]
    obj = 0
    for k in range(N):
        cons += [x[k + 1] == p.A @ x[k] + p.B @ u[k] + p.b, cp.abs(u[k]) <= p.umax]
        obj += cp.quad_form(cp.hstack([x[k], u[k]]), p.H)
    obj += cp.quad_form(x[N], p.H[:NX, :NX])
    prob = cp.Problem(cp.Minimize(obj), cons)
    U = np.zeros((BATCH, N, NU))
    for i in range(BATCH):
        s.value = p.x0[i]
        prob.solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12, max_iter=500)
        if prob.status != "optimal":
            raise RuntimeError(f"reference: row {i} {prob.status}")
        U[i] = u.value
    rel = 1e-7 * max(1.0, p.umax)
    upper, lower = U >= p.umax - rel, U <= -p.umax + rel
    th = torch.tensor(p.theta, dtype=DT, requires_grad=True)
    v, mult = _active_set_kkt(th, torch.tensor(p.x0, dtype=DT), p.umax, upper, lower)
    u0 = v[:, NX:NZ]
    (g,) = torch.autograd.grad(u0.sum(), th)
    uall = np.stack([v[:, k * NZ + NX : k * NZ + NZ].detach().numpy() for k in range(N)], 1)
    free_ok = np.all(np.abs(uall[~(upper | lower)]) <= p.umax * (1 + 1e-12))
    mu_min = float(mult[upper | lower].min()) if (upper | lower).any() else 0.0
    note = (
        f"active bounds {int((upper | lower).sum())}, free inputs within bounds {free_ok}, "
        f"min bound multiplier {mu_min:.2e}, |polished - Clarabel| {np.abs(uall - U).max():.1e}"
    )
    if not free_ok or mu_min < -1e-9:
        note += "  (ACTIVE SET CHECK FAILED)"
    return u0.detach().numpy(), g.numpy(), note


def _active_set_kkt(th, x0, umax, upper, lower):
    """Solve the QP with the given active bounds fixed, batched, differentiable in th.

    Variables per row: v = [x_0, u_0, x_1, u_1, ..., x_{N-1}, u_{N-1}, x_N] (248); stationarity
    rows of fixed inputs are replaced by u_i = bound. Returns v (B, 248) and the bound
    multipliers (B, N, nu) (>= 0 on the active set)."""
    A, Bm, b, H = split_theta(th)
    Hs = H + H.T
    nv = N * NZ + NX
    ne = (N + 1) * NX
    Hb = torch.block_diag(*([Hs] * N), Hs[:NX, :NX])
    E = torch.zeros(ne, nv, dtype=DT)
    E[:NX, :NX] = torch.eye(NX, dtype=DT)
    for k in range(N):
        r = NX + k * NX
        E[r : r + NX, k * NZ : k * NZ + NX] = -A
        E[r : r + NX, k * NZ + NX : (k + 1) * NZ] = -Bm
        E[r : r + NX, (k + 1) * NZ : (k + 1) * NZ + NX] = torch.eye(NX, dtype=DT)
    nb = x0.shape[0]
    fixed = torch.zeros(nb, nv, dtype=torch.bool)
    vfix = torch.zeros(nb, nv, dtype=DT)
    for k in range(N):
        sl = slice(k * NZ + NX, (k + 1) * NZ)
        fixed[:, sl] = torch.as_tensor(upper[:, k] | lower[:, k])
        vfix[:, sl] = umax * torch.as_tensor(upper[:, k], dtype=DT) - umax * torch.as_tensor(lower[:, k], dtype=DT)
    D = (~fixed).to(DT)
    top = torch.cat([D[:, :, None] * Hb + torch.diag_embed(1 - D), D[:, :, None] * E.T.expand(nb, -1, -1)], 2)
    bot = torch.cat([E.expand(nb, -1, -1), torch.zeros(nb, ne, ne, dtype=DT)], 2)
    K = torch.cat([top, bot], 1)
    e = torch.cat([x0, b.expand(nb, N, NX).reshape(nb, N * NX)], 1)
    rhs = torch.cat([(1 - D) * vfix, e], 1)
    sol = torch.linalg.solve(K, rhs)
    v, lam = sol[:, :nv], sol[:, nv:]
    grad_l = (Hb @ v.T).T + lam @ E  # (B, nv): stationarity residual without the bound multipliers
    mult = torch.zeros(nb, N, NU, dtype=DT)
    for k in range(N):
        r = -grad_l[:, k * NZ + NX : (k + 1) * NZ].detach()
        mult[:, k] = torch.where(torch.as_tensor(upper[:, k]), r, torch.where(torch.as_tensor(lower[:, k]), -r, 0))
    return v, mult


# --------------------------------------------------------------------------- solvers
@dataclass
class Solver:
    name: str
    nominal: Callable[[], Result]
    adjoint: Callable[[], Result]
    grad_slice: slice = field(default_factory=lambda: slice(0, NP))
