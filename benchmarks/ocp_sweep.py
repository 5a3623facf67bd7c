"""Robustness sweep of the stage-wise core (backend "ocp") through the public API (not a test).

Random MPCs (5) with theta in the model, the cost and the bounds: stable and unstable A (spectral radius
0.5-1.6), n = 2-5, m = 1-3, N = 3-15, stage weights W = M M' + 0.1 I and terminal weights from theta,
input bounds that bind (u_max from theta), soft constraints (5c) on states and inputs in half of the
problems (a terminal one in half of those), states up to 20 from the origin, batches of 1-16 (theta one
vector, or per-row rows). Each problem is compared with

* cvxpy + Clarabel solved directly (the first ``--ref-rows`` rows): the value V (5) and u_0;
* central finite differences, in a random direction, of V, Q (7) and u_0 w.r.t. theta and of V w.r.t.
  s (the sum over rows): dV/dtheta, dQ/dtheta, du_0/dtheta, dV/ds. Where the finite differences at
  two step sizes disagree (an active set changes within the step) the derivative is not judged.

A tenth of the problems get bounds(theta) with u_min > u_max in some rows: they must be reported as
infeasible (a ValueError naming those rows). Prints the counts: solved, agreeing with the reference,
infeasible correctly reported, failures (an MPCSolveError on a feasible problem, or a value, action or
derivative off the reference).

Run: ``PYTHONPATH=. python benchmarks/ocp_sweep.py [--problems 1000] [--seed 0]``.
"""

from __future__ import annotations

import argparse
import re
import time
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
import torch

from torch_mpcrl import MPC, Bounds, LinearModel, MPCSolveError, QuadraticCost, SoftConstraints

DT = torch.float64


@dataclass
class Case:
    """One random problem: its MPC, states, actions, theta rows and what the reference needs."""

    mpc: MPC
    states: torch.Tensor
    actions: torch.Tensor
    theta: torch.Tensor  # (p,) or (B, p)
    n: int
    m: int
    N: int
    gamma: float
    soft: SoftConstraints | None
    infeasible_rows: list[int]


def _sizes(n: int, m: int) -> dict[str, int]:
    return {"A": n * n, "B": n * m, "c": n, "M": (n + m) ** 2, "zr": n + m, "P": n * n, "umax": m}


def _split(theta: torch.Tensor, n: int, m: int) -> dict[str, torch.Tensor]:
    out, i = {}, 0
    for key, size in _sizes(n, m).items():
        out[key] = theta[:, i : i + size]
        i += size
    return out


def make_case(rng: np.random.Generator, infeasible: bool = False) -> Case:
    """A random problem of the sweep (module docstring)."""
    n, m, N = int(rng.integers(2, 6)), int(rng.integers(1, 4)), int(rng.integers(3, 16))
    Bsz = int(rng.integers(1, 17))
    gamma = float(rng.choice([1.0, 0.95]))
    A0 = rng.standard_normal((n, n))
    A0 *= rng.uniform(0.5, 1.6) / max(abs(np.linalg.eigvals(A0)))
    B0 = rng.standard_normal((n, m))
    c0 = 0.1 * rng.standard_normal(n)
    M0 = 0.7 * rng.standard_normal((n + m, n + m))
    zr0 = 0.5 * rng.standard_normal(n + m)
    P0 = 0.5 * rng.standard_normal((n, n))
    umax = rng.uniform(0.2, 3.0, m)
    theta0 = np.concatenate([A0.ravel(), B0.ravel(), c0, M0.ravel(), zr0, P0.ravel(), umax])

    def cost(th: torch.Tensor) -> QuadraticCost:
        d = _split(th, n, m)
        R = th.shape[0]
        M = d["M"].reshape(R, n + m, n + m)
        W = M @ M.mT + 0.1 * torch.eye(n + m, dtype=th.dtype)
        Pf = d["P"].reshape(R, n, n)
        P = Pf @ Pf.mT + torch.eye(n, dtype=th.dtype)
        return QuadraticCost(W, d["zr"], P, d["zr"][:, :n], th.new_zeros(R))

    def model(th: torch.Tensor) -> LinearModel:
        d = _split(th, n, m)
        R = th.shape[0]
        return LinearModel(d["A"].reshape(R, n, n), d["B"].reshape(R, n, m), d["c"])

    bad = sorted(rng.choice(Bsz, size=int(rng.integers(1, Bsz + 1)), replace=False).tolist()) if infeasible else []

    def bounds(th: torch.Tensor) -> Bounds:
        u_max = _split(th, n, m)["umax"]
        u_min = -torch.full_like(u_max, 1.5)
        if bad:
            u_min = u_min.clone()
            u_min[bad] = u_max[bad].detach() + 1.0
        return Bounds(u_min=u_min, u_max=u_max)

    soft = None
    if rng.random() < 0.5:
        n_c = int(rng.integers(1, 3))
        C, D = rng.standard_normal((n_c, n)), rng.standard_normal((n_c, m)) * (rng.random() < 0.5)
        e, psi = rng.uniform(0.1, 1.0, n_c), rng.uniform(0.5, 20.0, n_c)
        if rng.random() < 0.5:
            C_N, e_N, psi_N = rng.standard_normal((1, n)), rng.uniform(0.1, 1.0, 1), rng.uniform(0.5, 20, 1)
            soft = SoftConstraints(C, D, e, psi, C_N, e_N, psi_N)
        else:
            soft = SoftConstraints(C, D, e, psi)
    mpc = MPC(A0, B0, horizon=N, cost=cost, theta0=theta0, gamma=gamma, c=c0, u_min=np.full(m, -1.5), u_max=umax,
              soft=soft, model=model, bounds=bounds)  # fmt: skip
    scale = float(rng.choice([1.0, 3.0, 20.0]))
    states = torch.as_tensor(scale * rng.standard_normal((Bsz, n)), dtype=DT)
    lo, hi = -1.5, torch.as_tensor(umax, dtype=DT)
    actions = lo + (hi - lo) * torch.as_tensor(rng.uniform(0.0, 1.0, (Bsz, m)), dtype=DT)
    th = torch.as_tensor(theta0, dtype=DT)
    if rng.random() < 0.5 or bad:
        th = th.expand(Bsz, -1) + 0.01 * torch.as_tensor(rng.standard_normal((Bsz, th.numel())), dtype=DT)
        th[:, -m:] = torch.as_tensor(umax, dtype=DT)  # keep u_max(theta) = the bounds the actions were drawn in
    return Case(mpc, states, actions, th, n, m, N, gamma, soft, bad)


def reference(case: Case, row: int, action: np.ndarray | None = None) -> tuple[float, np.ndarray]:
    """V (or Q with ``action``) and u_0 of one row by cvxpy + Clarabel."""
    n, m, N, g = case.n, case.m, case.N, case.gamma
    th = case.theta if case.theta.dim() == 2 else case.theta[None]
    t = th[row : row + 1] if th.shape[0] > 1 else th
    W, zr, P, xr, V0 = (x[0].detach().numpy() for x in case.mpc.cost(t))
    A, Bm, c = (x[0].detach().numpy() for x in case.mpc._model_fn(t))  # type: ignore[misc]
    u_max = _split(t, n, m)["umax"][0].numpy()
    s = case.states[row].numpy()
    x, u = cp.Variable((N + 1, n)), cp.Variable((N, m))
    W = 0.5 * (W + W.T)
    obj = V0 + sum(g**k * cp.quad_form(cp.hstack([x[k], u[k]]) - zr, W) for k in range(N))
    obj += g**N * cp.quad_form(x[N] - xr, 0.5 * (P + P.T))
    cons = [x[0] == s]
    for k in range(N):
        cons += [x[k + 1] == A @ x[k] + Bm @ u[k] + c]
        if not (action is not None and k == 0):
            cons += [u[k] <= u_max, u[k] >= -1.5]
    if action is not None:
        cons += [u[0] == action]
    sf = case.soft
    if sf is not None:
        sig = cp.Variable((N, sf.C.shape[0]), nonneg=True)
        obj += cp.sum(sig @ sf.psi)
        cons += [sf.C @ x[k] + sf.D @ u[k] <= sf.e + sig[k] for k in range(N)]
        if sf.C_N is not None:
            sN = cp.Variable(sf.C_N.shape[0], nonneg=True)
            obj += sf.psi_N @ sN
            cons += [sf.C_N @ x[N] <= sf.e_N + sN]
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10, max_iter=500)
    if prob.status != "optimal":
        raise RuntimeError(f"reference status {prob.status}")
    return float(prob.value), np.asarray(u.value[0])


def _fd(f, h: float) -> float:
    return (f(h) - f(-h)) / (2 * h)


def derivatives(case: Case, rng: np.random.Generator) -> dict[str, tuple[float, float, float]]:
    """(autograd, fd at h = 1e-6, fd at h = 1e-5 or nan) of the directional derivatives, summed over rows.

    The second step size is only tried where autograd and the first disagree.
    """
    mpc, s, a = case.mpc, case.states, case.actions
    d_th = torch.as_tensor(rng.standard_normal(case.theta.shape[-1]), dtype=DT)
    d_th[-case.m :] *= 0.1
    d_s = torch.as_tensor(rng.standard_normal(s.shape), dtype=DT)
    fns = {
        "dV/dtheta": lambda th, st: mpc.value(st, th).sum(),
        "dQ/dtheta": lambda th, st: mpc.q_value(st, a, th).sum(),
        "du0/dtheta": lambda th, st: mpc.policy(st, th).sum(),
        "dV/ds": lambda th, st: mpc.value(st, th).sum(),
    }
    out = {}
    for name, f in fns.items():
        wrt_s = name == "dV/ds"
        x = (s if wrt_s else case.theta).clone().requires_grad_(True)
        (g,) = torch.autograd.grad(f(case.theta, x) if wrt_s else f(x, s), x)
        d = d_s if wrt_s else d_th
        ad = float((g * d).sum())
        with torch.no_grad():
            at = (lambda h: float(f(case.theta, s + h * d))) if wrt_s else (lambda h: float(f(case.theta + h * d, s)))
            fd2 = _fd(at, 1e-6)
            fd1 = _fd(at, 1e-5) if abs(ad - fd2) > 2e-5 * (1 + abs(fd2)) else float("nan")
        out[name] = (ad, fd1, fd2)
    return out


def run_case(case: Case, rng: np.random.Generator, ref_rows: int) -> tuple[str, str]:
    """(outcome, detail): outcome one of solved_agreeing, infeasible_reported, failure, reference_failed."""
    if case.infeasible_rows:
        try:
            case.mpc.value(case.states, case.theta)
        except ValueError as e:
            found = re.search(r"rows \[([^\]]*)\]", str(e))
            rows = [int(r) for r in found.group(1).split(",")] if found else []
            if "u_min > u_max" in str(e) and rows == case.infeasible_rows:
                return "infeasible_reported", ""
            return "failure", f"wrong infeasibility report: {e}"
        return "failure", "infeasible problem solved"
    try:
        with torch.no_grad():
            sol = case.mpc(case.states, theta=case.theta)
            q = case.mpc.q_value(case.states, case.actions, case.theta)
    except MPCSolveError as e:
        return "failure", f"MPCSolveError {e}"
    detail = []
    for row in range(min(ref_rows, case.states.shape[0])):
        try:
            v_ref, u_ref = reference(case, row)
            q_ref, _ = reference(case, row, case.actions[row].numpy())
        except Exception as e:  # noqa: BLE001 - a reference that fails is counted, not judged
            return "reference_failed", str(e)
        for name, got, want in (("V", float(sol.value[row]), v_ref), ("Q", float(q[row]), q_ref)):
            if abs(got - want) > 1e-6 * (1 + abs(want)):
                detail.append(f"{name} row {row}: {got} vs {want}")
        if np.abs(sol.action[row].numpy() - u_ref).max() > 1e-5 * (1 + np.abs(u_ref).max()):
            detail.append(f"u0 row {row}: {sol.action[row].numpy()} vs {u_ref}")
    unjudged = []
    try:
        found = derivatives(case, rng)
    except MPCSolveError as e:  # a solve at a finite-difference point
        return "failure", f"MPCSolveError in the derivatives: {e}"
    for name, (ad, fd1, fd2) in found.items():
        scale = 1 + abs(fd2)
        if abs(ad - fd2) <= 2e-5 * scale:
            continue
        if abs(fd1 - fd2) > 1e-5 * scale:
            unjudged.append(name)  # an active set changes within the step
        else:
            detail.append(f"{name}: autograd {ad} vs fd {fd2}")
    if detail:
        return "failure", "; ".join(detail)
    return "solved_agreeing", ",".join(unjudged)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ref-rows", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    counts = {"solved_agreeing": 0, "infeasible_reported": 0, "failure": 0, "reference_failed": 0}
    unjudged = 0
    t0 = time.time()
    for i in range(args.problems):
        case = make_case(rng, infeasible=(i % 10 == 9))
        outcome, detail = run_case(case, rng, args.ref_rows)
        counts[outcome] += 1
        unjudged += bool(detail) and outcome == "solved_agreeing"
        if outcome in ("failure", "reference_failed"):
            print(f"problem {i} (n={case.n} m={case.m} N={case.N} B={case.states.shape[0]}): {outcome}: {detail}")
        if (i + 1) % 25 == 0:
            print(f"after {i + 1} problems ({time.time() - t0:.0f} s): {counts}, unjudged {unjudged}", flush=True)
    print(f"{args.problems} problems in {time.time() - t0:.0f} s: {counts}")
    print(f"  (of the solved, {unjudged} had a derivative left unjudged: finite differences at two steps disagree)")


if __name__ == "__main__":
    main()
