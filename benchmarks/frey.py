"""Frey et al., "Differentiable Nonlinear MPC" (arXiv 2505.01353), Table 1, side by side (not a test).

The bounded LQR of the paper's public code (FreyJo/differentiable_nmpc,
``benchmark_diff_mpc/linear_mpc.py``, ``diff_acados.py``, ``test_linear_mpc.py``): batch 128,
N = 20, nx = 8, nu = 4, theta = (A, B, b, H) shared by the batch (248 parameters, in acados'
``p_global`` order: A and B column-major, then b, then H column-major):

    min sum_{k<N} z_k' H z_k + x_N' H[:nx, :nx] x_N,  z_k = [x_k; u_k]
    s.t. x_{k+1} = A x_k + B u_k + b,  x_0 = s,  |u_k| <= umax,  umax in {1e4, 1}

with ``np.random.seed(42)``, then A = I + 0.2 randn(8, 8), B = randn(8, 4), b = randn(8), H = I, then
the 128 initial states s = randn(128, 8) (the order of the paper's ``test_linear_mpc.py``; its
``main_experiment`` loads the states from ``x0_initial_submission.npy``, which the repository does
not publish; ``--draws main`` gives the draws of its earlier ``main_experiment``: seeded once, then
per umax the states first, then A, B, b).

Timed, for each solver: the nominal solve of the 128 rows, and the solve plus the adjoint of
sum over rows of u_0 w.r.t. the 248 parameters, interleaved round by round in this one process
(median of the timed repeats; a solver's cell stops repeating once its timed total exceeds
``--budget`` seconds), torch and acados on one thread. Each solver is called once untimed first
(warm-up: Numba and cvxpygen compilation, acados' first call); that call's u_0 and adjoint are
compared with the reference. Solvers (each skipped with the reason when it cannot be imported):

* torch_mpcrl, theta in the model: ``MPC(A, B, N, cost=..., theta0=..., model=..., u_min, u_max)``,
  all 248 parameters through the public API (the theta vector passed to ``mpc.policy``);
* torch_mpcrl, constant model (A, B, b fixed), theta = H only (144 parameters; the adjoint is
  compared on H's entries);
* torch_mpcrl from ``benchmarks/frey_core.py``'s ``frey_problem(umax, seed=42) -> (mpc, states)``
  where that file exists;
* acados v0.5.1 (``benchmarks/acados/build.sh``): as ``diff_acados.py``: SQP with one iteration,
  PARTIAL_CONDENSING_HPIPM, exact Hessian (for the adjoint), ``p_global`` with
  ``set_p_global_and_precompute_dependencies``, ``AcadosOcpBatchSolver`` with one thread,
  ``setup_qp_matrices_and_factorize`` + ``eval_adjoint_solution_sensitivity``; and a second row
  with HPIPM's tolerance at 1e-12 and 200 QP iterations (not the paper's settings: with HPIPM's own
  tolerance acados' u_0 is 1e-6 and its adjoint 4e-3 off at umax = 1);
* mpc.pytorch (``mpc``) as ``solve_using_mpc_pytorch``: lqr_iter=100, eps=1e-6;
* cvxpygen (OSQP, eps 1e-6, gradient=True) + cvxpylayers, row by row as ``solve_using_cvxpy``;
* cvxpylayers' default (diffcp: SCS, backward mode lsqr) on the same cvxpy program, batched over the
  states, diffcp's n_jobs 1 (its default -1 is a thread pool over all cores);
* qpth on the QP over (x_0..x_N, u_0..u_{N-1}), batched (its data expanded to the batch: qpth
  averages the gradients of unbatched Q, G, h, A over the batch instead of summing them).

Reference: cvxpy + Clarabel (tight tolerances) per row, then polished on its active set: the
equality-constrained QP with the active bounds fixed, solved exactly (float64 KKT, in torch), whose
autograd gives the reference adjoint; the active set is checked (free inputs within bounds, bound
multipliers >= 0). Printed: max |u_0 - u_0_ref| and max |adjoint - adjoint_ref|.

Run:  source /work/acados_build/env.sh   # after bash benchmarks/acados/build.sh (optional)
      python benchmarks/frey.py [--umax 1e4 1] [--rounds 5] [--budget 60] [--skip qpth ...]
"""

from __future__ import annotations

import argparse
import importlib
import os
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from frey_problem import (  # noqa: E402  (the benchmarks folder is on sys.path above)
    BATCH,
    DT,
    NP,
    NU,
    NX,
    NZ,
    TOL,
    Failure,
    N,
    Problem,
    Result,
    Solver,
    flat_grad,
    problems,
    reference,
    split_theta,
)


def torch_mpcrl_model(p: Problem) -> Solver:
    from torch_mpcrl.mpc import MPC, LinearModel, MPCSolveError, QuadraticCost

    def cost(theta):
        *_, H = split_theta(theta)
        W = 0.5 * (H + H.transpose(-1, -2))  # z'Wz == z'Hz for any H
        nb = theta.shape[0]
        zeros = theta.new_zeros
        return QuadraticCost(W, zeros(nb, NZ), W[:, :NX, :NX], zeros(nb, NX), zeros(nb))

    def model(theta):
        A, B, b, _ = split_theta(theta)
        return LinearModel(A, B, b)

    um = p.umax * np.ones(NU)
    mpc = MPC(p.A, p.B, N, cost=cost, theta0=p.theta, model=model, c=p.b, u_min=-um, u_max=um)
    x0 = torch.tensor(p.x0, dtype=DT)
    return _torch_solver(f"torch_mpcrl, theta in the model (`model=`, backend {mpc.backend})", mpc, x0, MPCSolveError)


def torch_mpcrl_constant(p: Problem) -> Solver:
    from torch_mpcrl.mpc import MPC, MPCSolveError, QuadraticCost

    def cost(theta):
        H = theta.reshape(-1, NZ, NZ).transpose(-1, -2)
        W = 0.5 * (H + H.transpose(-1, -2))
        nb = theta.shape[0]
        zeros = theta.new_zeros
        return QuadraticCost(W, zeros(nb, NZ), W[:, :NX, :NX], zeros(nb, NX), zeros(nb))

    um = p.umax * np.ones(NU)
    mpc = MPC(p.A, p.B, N, cost=cost, theta0=p.H.flatten("F"), c=p.b, u_min=-um, u_max=um)
    x0 = torch.tensor(p.x0, dtype=DT)
    s = _torch_solver(f"torch_mpcrl, constant model, theta = H only (backend {mpc.backend})", mpc, x0, MPCSolveError)
    s.grad_slice = slice(NP - NZ * NZ, NP)
    return s


def torch_mpcrl_core(p: Problem) -> Solver:
    try:
        core = importlib.import_module("frey_core")
    except ImportError as e:
        raise Skip(f"benchmarks/frey_core.py not importable ({e})") from e
    from torch_mpcrl.mpc import MPCSolveError

    mpc, states = core.frey_problem(p.umax, seed=42)
    states = torch.as_tensor(states, dtype=DT)
    if mpc.theta.numel() != NP:
        raise Skip(f"frey_core's theta has {mpc.theta.numel()} entries, not {NP}")
    same = states.shape == (BATCH, NX) and torch.equal(states, torch.tensor(p.x0, dtype=DT))
    same = same and torch.allclose(mpc.theta.detach(), torch.tensor(p.theta, dtype=DT), rtol=0, atol=0)
    s = _torch_solver("torch_mpcrl, frey_core.frey_problem", mpc, states, MPCSolveError)
    if not same:
        s.name += " (other states/theta than this script: agreement not comparable)"
    return s


def _torch_solver(name, mpc, x0, err) -> Solver:
    theta0 = mpc.theta.detach().clone()

    def run(adjoint: bool) -> Result:
        th = theta0.clone().requires_grad_(adjoint)
        try:
            if adjoint:
                u0 = mpc.policy(x0, th)
                (g,) = torch.autograd.grad(u0.sum(), th)
                return Result(u0.detach().numpy(), g.numpy())
            with torch.no_grad():
                return Result(mpc.policy(x0, th).numpy(), None)
        except err as e:
            raise Failure(f"MPCSolveError rows {e.rows} ({sorted(set(e.status))})") from e

    return Solver(name, lambda: run(False), lambda: run(True))


class Skip(Exception):
    """A peer is not available (the message says why)."""


def acados(p: Problem, workdir: Path, tight: bool = False) -> Solver:
    if not os.environ.get("ACADOS_SOURCE_DIR"):
        raise Skip("ACADOS_SOURCE_DIR not set (bash benchmarks/acados/build.sh; source /work/acados_build/env.sh)")
    try:
        import casadi as ca
        from acados_template import AcadosOcp, AcadosOcpBatchSolver
    except ImportError as e:
        raise Skip(f"acados_template not importable ({e})") from e

    def build(sens: bool):
        tag = f"frey_{'sens' if sens else 'nom'}_{'1e4' if p.umax > 1 else 'u1'}{'_tight' if tight else ''}"
        ocp = AcadosOcp()
        model = ocp.model
        model.x = ca.SX.sym("x", NX)
        model.u = ca.SX.sym("u", NU)
        model.name = tag
        A = ca.SX.sym("A", NX, NX)
        B = ca.SX.sym("B", NX, NU)
        b = ca.SX.sym("b", NX)
        H = ca.SX.sym("H", NZ, NZ)
        flat = [m.reshape((m.shape[0] * m.shape[1], 1)) for m in (A, B, b, H)]
        model.p_global = ca.vertcat(*flat)
        ocp.p_global_values = p.theta
        ocp.solver_options.integrator_type = "DISCRETE"
        model.disc_dyn_expr = A @ model.x + B @ model.u + b
        ocp.cost.cost_type = "EXTERNAL"
        ocp.cost.cost_type_e = "EXTERNAL"
        xu = ca.vertcat(model.x, model.u)
        model.cost_expr_ext_cost = ca.mtimes([xu.T, H, xu])
        model.cost_expr_ext_cost_e = ca.mtimes([model.x.T, H[:NX, :NX], model.x])
        ocp.constraints.lbu = -p.umax * np.ones(NU)
        ocp.constraints.ubu = p.umax * np.ones(NU)
        ocp.constraints.idxbu = np.arange(NU)
        ocp.constraints.x0 = p.x0[0]
        ocp.solver_options.tf = N
        ocp.solver_options.N_horizon = N
        ocp.solver_options.qp_solver = "PARTIAL_CONDENSING_HPIPM"
        if sens:
            ocp.solver_options.hessian_approx = "EXACT"
            ocp.solver_options.with_solution_sens_wrt_params = True
        ocp.solver_options.nlp_solver_type = "SQP"
        ocp.solver_options.with_batch_functionality = True
        ocp.solver_options.tol = 1e-7
        ocp.solver_options.nlp_solver_max_iter = 1
        if tight:  # not the paper's settings: HPIPM to 1e-12 with up to 200 iterations (default: its own, 50)
            ocp.solver_options.qp_tol = 1e-12
            ocp.solver_options.qp_solver_iter_max = 200
        ocp.code_export_directory = str(workdir / f"c_generated_code_{tag}")
        cwd = os.getcwd()
        os.chdir(workdir)  # acados writes its json and build files relative to the cwd
        try:
            solver = AcadosOcpBatchSolver(
                ocp, N_batch_max=BATCH, num_threads_in_batch_solve=1, json_file=f"{tag}.json", verbose=False
            )
        finally:
            os.chdir(cwd)
        return ocp, solver

    ocp_n, nom = build(False)
    ocp_s, sen = build(True)
    seed_u = np.ones((BATCH, NU, 1))

    def run(solver, ocp, adjoint: bool) -> Result:
        for j in range(BATCH):
            solver.ocp_solvers[j].set(0, "lbx", p.x0[j])
            solver.ocp_solvers[j].set(0, "ubx", p.x0[j])
        for j in range(BATCH):
            solver.ocp_solvers[j].set_p_global_and_precompute_dependencies(ocp.p_global_values)
        solver.solve()
        u = solver.get_flat("u").reshape(BATCH, N, NU)
        g = None
        if adjoint:
            solver.setup_qp_matrices_and_factorize()
            sens = solver.eval_adjoint_solution_sensitivity(seed_x=None, seed_u=[(0, seed_u)], sanity_checks=False)
            g = np.sum(sens, axis=0).flatten()
        status = Counter(int(solver.ocp_solvers[j].status) for j in range(BATCH))
        return Result(u[:, 0].copy(), g, f"status {dict(status)}")

    return Solver(
        "acados 0.5.1 (SQP 1 it, PARTIAL_CONDENSING_HPIPM, batch solver 1 thread)"
        + (", QP tol 1e-12, 200 QP its" if tight else ""),
        lambda: run(nom, ocp_n, False),
        lambda: run(sen, ocp_s, True),
    )


def mpc_pytorch(p: Problem) -> Solver:
    try:
        from mpc import mpc
        from mpc.dynamics import AffineDynamics
        from mpc.mpc import QuadCost
    except ImportError as e:
        raise Skip(f"mpc.pytorch not importable ({e}); pip install mpc==0.0.6 --no-deps") from e
    T = N + 1
    lbu = torch.full((T, BATCH, NU), -p.umax, dtype=DT)
    ubu = torch.full((T, BATCH, NU), p.umax, dtype=DT)
    x0 = torch.tensor(p.x0, dtype=DT)

    def run(adjoint: bool) -> Result:
        A, B, b, H = (torch.tensor(m, dtype=DT, requires_grad=adjoint) for m in (p.A, p.B, p.b, p.H))
        c = torch.zeros(NZ, dtype=DT)
        solver = mpc.MPC(
            NX,
            NU,
            T,
            u_lower=lbu,
            u_upper=ubu,
            lqr_iter=100,
            backprop=adjoint,
            exit_unconverged=False,
            eps=TOL,
            n_batch=BATCH,
            verbose=-1,
        )
        _, u, _ = solver(x0, QuadCost(H, c), AffineDynamics(A, B, b))
        g = None
        if adjoint:
            u[0].sum().backward()
            g = flat_grad(*(m.grad.numpy() for m in (A, B, b, H)))
        return Result(u[0].detach().numpy(), g)

    return Solver("mpc.pytorch 0.0.6 (lqr_iter 100, eps 1e-6)", lambda: run(False), lambda: run(True))


def _cvxpy_program(p: Problem):
    """The paper's cvxpy program (solve_using_cvxpy): tau (12, N+1), 0.5 ||C_sqrt tau_t||^2."""
    import cvxpy as cp

    T = N + 1
    tau = cp.Variable((NZ, T), name="tau")
    A = cp.Parameter((NX, NX), name="A")
    B = cp.Parameter((NX, NU), name="B")
    b = cp.Parameter(NX, name="b")
    C_sqrt = cp.Parameter((NZ, NZ), name="C_sqrt")
    x_init = cp.Parameter(NX, name="x_init")
    cons = [tau[:NX, 0] == x_init]
    objs = []
    for t in range(T):
        objs.append(0.5 * cp.sum_squares(C_sqrt @ tau[:, t]))
        cons += [-p.umax <= tau[NX:, t], tau[NX:, t] <= p.umax]
        if t + 1 < T:
            cons.append(tau[:NX, t + 1] == A @ tau[:NX, t] + B @ tau[NX:, t] + b)
    prob = cp.Problem(cp.Minimize(sum(objs)), cons)
    assert prob.is_dpp()
    return prob, [A, B, b, C_sqrt, x_init], tau


def cvxpygen_layers(p: Problem, workdir: Path) -> Solver:
    try:
        from cvxpygen import cpg
        from cvxpylayers.interfaces import SolverInterface
        from cvxpylayers.torch import CvxpyLayer
    except ImportError as e:
        raise Skip(f"cvxpygen / cvxpylayers not importable ({e})") from e
    prob, params, tau = _cvxpy_program(p)
    name = f"frey_cpg_{'1e4' if p.umax > 1 else 'u1'}"
    if not (workdir / name / "cpg_solver.py").exists():
        cwd = os.getcwd()
        os.chdir(workdir)
        try:
            cpg.generate_code(prob, code_dir=name, solver="OSQP", gradient=True, wrapper=True, prefix=name)
        finally:
            os.chdir(cwd)
    sys.path.insert(0, str(workdir))
    module = importlib.import_module(f"{name}.cpg_solver")
    layer = CvxpyLayer(
        prob,
        parameters=params,
        variables=[tau],
        solver=SolverInterface.from_codegen(solve_and_state=module.forward, gradient=module.backward),
    )
    x0 = torch.tensor(p.x0, dtype=DT)
    settings = {"warm_start": True, "eps_abs": TOL, "eps_rel": TOL, "max_iter": 100000}

    def run(adjoint: bool) -> Result:
        A, B, b, H = (torch.tensor(m, dtype=DT, requires_grad=adjoint) for m in (p.A, p.B, p.b, p.H))
        C_sqrt = torch.linalg.cholesky(H, upper=True)
        u0 = []
        for i in range(BATCH):
            upd = ["A", "B", "b", "C_sqrt", "x_init"] if i == 0 else ["x_init"]
            (t,) = layer(A, B, b, C_sqrt, x0[i], solver_args={"updated_params": upd, **settings})
            u0.append(t[NX:, 0])
        u0 = torch.stack(u0)
        g = None
        if adjoint:
            u0.sum().backward()
            g = flat_grad(*(m.grad.numpy() for m in (A, B, b, H)))
        return Result(u0.detach().numpy(), g)

    return Solver("cvxpygen (OSQP, eps 1e-6) + cvxpylayers, row by row", lambda: run(False), lambda: run(True))


def cvxpylayers_default(p: Problem) -> Solver:
    try:
        from cvxpylayers.torch import CvxpyLayer
    except ImportError as e:
        raise Skip(f"cvxpylayers not importable ({e})") from e
    prob, params, tau = _cvxpy_program(p)
    layer = CvxpyLayer(prob, parameters=params, variables=[tau])
    x0 = torch.tensor(p.x0, dtype=DT)

    def run(adjoint: bool) -> Result:
        A, B, b, H = (torch.tensor(m, dtype=DT, requires_grad=adjoint) for m in (p.A, p.B, p.b, p.H))
        C_sqrt = torch.linalg.cholesky(H, upper=True)
        jobs = {"n_jobs_forward": 1, "n_jobs_backward": 1} if adjoint else {"n_jobs_forward": 1}
        (t,) = layer(A, B, b, C_sqrt, x0, solver_args=jobs)
        u0 = t[:, NX:, 0]
        g = None
        if adjoint:
            u0.sum().backward()
            g = flat_grad(*(m.grad.numpy() for m in (A, B, b, H)))
        return Result(u0.detach().numpy(), g)

    name = "cvxpylayers default (diffcp: SCS, lsqr backward), batched, 1 job"
    return Solver(name, lambda: run(False), lambda: run(True))


def qpth_solver(p: Problem) -> Solver:
    try:
        from qpth.qp import QPFunction, QPSolvers
    except ImportError as e:
        raise Skip(f"qpth not importable ({e}); pip install qpth --no-deps") from e
    nv, ne = N * NZ + NX, (N + 1) * NX
    x0 = torch.tensor(p.x0, dtype=DT)
    sel = torch.zeros(N * NU, nv, dtype=DT)
    for k in range(N):
        sel[k * NU : (k + 1) * NU, k * NZ + NX : (k + 1) * NZ] = torch.eye(NU, dtype=DT)
    G = torch.cat([sel, -sel])
    h = torch.full((2 * N * NU,), p.umax, dtype=DT)

    def run(adjoint: bool) -> Result:
        A, B, b, H = (torch.tensor(m, dtype=DT, requires_grad=adjoint) for m in (p.A, p.B, p.b, p.H))
        Hs = H + H.T  # 0.5 v'Qv = sum z'Hz
        Q = torch.block_diag(*([Hs] * N), Hs[:NX, :NX])
        E = torch.zeros(ne, nv, dtype=DT)
        E[:NX, :NX] = torch.eye(NX, dtype=DT)
        for k in range(N):
            r = NX + k * NX
            E[r : r + NX, k * NZ : k * NZ + NX] = -A
            E[r : r + NX, k * NZ + NX : (k + 1) * NZ] = -B
            E[r : r + NX, (k + 1) * NZ : (k + 1) * NZ + NX] = torch.eye(NX, dtype=DT)
        e = torch.cat([x0, b.expand(BATCH, N, NX).reshape(BATCH, N * NX)], 1)
        # qpth averages (not sums) the gradients of unbatched Q, G, h, A over the batch: pass them expanded
        Qb, Eb = Q.expand(BATCH, nv, nv), E.expand(BATCH, ne, nv)
        Gb, hb, pb = G.expand(BATCH, *G.shape), h.expand(BATCH, -1), torch.zeros(BATCH, nv, dtype=DT)
        v = QPFunction(verbose=-1, solver=QPSolvers.PDIPM_BATCHED)(Qb, pb, Gb, hb, Eb, e)
        u0 = v[:, NX:NZ]
        g = None
        if adjoint:
            u0.sum().backward()
            g = flat_grad(*(m.grad.numpy() for m in (A, B, b, H)))
        return Result(u0.detach().numpy(), g)

    return Solver("qpth 0.0.18 (PDIPM batched)", lambda: run(False), lambda: run(True))


# --------------------------------------------------------------------------- driver
def load() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def fmt_ms(times: list[float] | None, fail: str | None) -> str:
    if fail:
        return "fails"
    if not times:
        return "-"
    return f"{1e3 * statistics.median(times):.1f} ms (n={len(times)})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--umax", type=float, nargs="+", default=[1e4, 1.0])
    ap.add_argument("--rounds", type=int, default=5, help="timed rounds (interleaved)")
    ap.add_argument("--budget", type=float, default=60.0, help="s of timed calls per cell before it stops repeating")
    ap.add_argument("--draws", choices=["test", "main"], default="test", help="the paper's draw order (see doc)")
    ap.add_argument("--skip", nargs="*", default=[], help="solver keys to skip: " + ", ".join(MAKERS))
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "frey_bench")
    args = ap.parse_args()
    torch.set_num_threads(1)
    args.workdir.mkdir(parents=True, exist_ok=True)
    print(f"# Frey et al. Table 1, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, torch {torch.__version__}")
    print(f"load before: {load()}")
    tables = []
    for p in problems(args.umax, args.draws):
        print(f"\n## umax = {p.umax:g}")
        t0 = time.perf_counter()
        u_ref, g_ref, note = reference(p)
        print(f"reference (cvxpy + Clarabel, polished on its active set, {time.perf_counter() - t0:.1f} s): {note}")
        solvers: list[tuple[str, Solver]] = []
        for key, make in MAKERS.items():
            if key in args.skip:
                print(f"- {key}: skipped (--skip)")
                continue
            try:
                solvers.append((key, make(p, args.workdir)))
            except Skip as e:
                print(f"- {key}: skipped: {e}")
            except Exception as e:  # a peer that fails to build is reported, not fatal
                print(f"- {key}: setup failed: {type(e).__name__}: {e}")
                traceback.print_exc(limit=3)
        times: dict[tuple[str, str], list[float]] = {}
        fails: dict[tuple[str, str], str] = {}
        for key, s in solvers:  # warm-up and agreement
            for mode in ("nominal", "adjoint"):
                t0 = time.perf_counter()
                try:
                    r = getattr(s, mode)()
                except Failure as e:
                    fails[key, mode] = str(e)
                    print(f"- {s.name}, {mode}: FAILS: {e}")
                    continue
                except Exception as e:  # a peer's error is its failure, not the benchmark's
                    fails[key, mode] = f"{type(e).__name__}: {e}"
                    print(f"- {s.name}, {mode}: FAILS: {fails[key, mode]}")
                    continue
                dt = time.perf_counter() - t0
                du = np.abs(r.u0 - u_ref).max()
                msg = f"- {s.name}, {mode} (warm-up {dt:.2f} s): max|u0 - ref| {du:.1e}"
                msg += f", rows off by > 1e-6: {int((np.abs(r.u0 - u_ref).max(1) > 1e-6).sum())}"
                if r.grad is not None:
                    ref = g_ref[s.grad_slice]
                    dg = np.abs(r.grad - ref).max()
                    msg += f"; max|adjoint - ref| {dg:.1e} (|ref|_max {np.abs(ref).max():.2g}, {ref.size} entries)"
                if r.note:
                    msg += f"; {r.note}"
                print(msg, flush=True)
        for rnd in range(args.rounds):  # timed, interleaved; the order rotates each round
            order = solvers[rnd % max(1, len(solvers)) :] + solvers[: rnd % max(1, len(solvers))]
            for key, s in order:
                for mode in ("nominal", "adjoint"):
                    cell = times.setdefault((key, mode), [])
                    if (key, mode) in fails or sum(cell) > args.budget:
                        continue
                    t0 = time.perf_counter()
                    try:
                        getattr(s, mode)()
                    except Exception as e:
                        fails[key, mode] = f"{type(e).__name__}: {e}" if not isinstance(e, Failure) else str(e)
                        continue
                    cell.append(time.perf_counter() - t0)
            print(f"round {rnd + 1}/{args.rounds} done, load {os.getloadavg()[0]:.2f}", flush=True)
        tables.append((p, solvers, times, fails))
    print(f"\nload after: {load()}\n")
    header = "| solver |"
    rule = "|---|"
    for p, *_ in tables:
        header += f" nominal, umax {p.umax:g} | ratio | adjoint, umax {p.umax:g} | ratio |"
        rule += "---:|---:|---:|---:|"
    print(header)
    print(rule)
    names: dict[str, str] = {}
    for _, solvers, *_ in tables:
        names.update({k: s.name for k, s in solvers})
    for key, name in names.items():
        row = f"| {name} |"
        for _, _, times, fails in tables:
            for mode in ("nominal", "adjoint"):
                t, f, ref = times.get((key, mode)), fails.get((key, mode)), times.get(("acados", mode))
                row += f" {fmt_ms(t, f)} |"
                ratio = statistics.median(t) / statistics.median(ref) if t and ref and not f else None
                row += f" {ratio:.2f} |" if ratio else " - |"
        print(row)
    print("\nratio: time / acados's time (same umax, same column); > 1 is slower than acados.")
    for (_, _, _, fails), p in zip(tables, [t[0] for t in tables]):
        for (key, mode), msg in fails.items():
            print(f"failure, umax {p.umax:g}, {names[key]}, {mode}: {msg}")


MAKERS: dict[str, Callable[[Problem, Path], Solver]] = {
    "torch_mpcrl_model": lambda p, w: torch_mpcrl_model(p),
    "torch_mpcrl_constant": lambda p, w: torch_mpcrl_constant(p),
    "torch_mpcrl_core": lambda p, w: torch_mpcrl_core(p),
    "acados": acados,
    "acados_tight": lambda p, w: acados(p, w, tight=True),
    "mpc_pytorch": lambda p, w: mpc_pytorch(p),
    "cvxpygen": cvxpygen_layers,
    "cvxpylayers": lambda p, w: cvxpylayers_default(p),
    "qpth": lambda p, w: qpth_solver(p),
}

if __name__ == "__main__":
    main()
