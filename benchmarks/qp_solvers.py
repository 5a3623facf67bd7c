"""Which compiled QP core for the native layer: a measurement on the cart pendulum (not a test).

The QP is the cart pendulum's Q problem (7) (N = 30, u_0 = a fixed, |u_k| <= 7) as the
native backend solves it: cvxpylayers' canonical QP, reduced by ``NativeQP`` with its
orthonormal null-space basis to

    minimise 1/2 w' H w + g' w   subject to   lo <= C w <= up

(29 variables; the 58 one-sided rows G w <= h of ``NativeQP`` are 29 two-sided bounds on
u_1..u_29, paired here for the solvers that take two-sided rows). The (P, q, [A|b])
values are taken from an ordinary ``task.mpc.q_value(s, a, theta=...)`` call (the
solver's ``solve_torch_batch`` is wrapped to record its inputs) and reduced with the
solver's own ``_structure`` / ``_reduce``, so every solver below sees exactly the
problem the layer solves.

Solvers, each called as a core would be: torch tensors (H, g, h) of a batch in, torch
(w, duals) out, the conversion included in the time:

  torch IPM        ``torch_mpcrl.qp.solve_reduced`` (batched, the current core; rows with
                   no active bound are solved in closed form)
  daqp.solve       DAQP's one-shot function, cold
  daqp.Model       one ``daqp.Model`` set up once, ``update(H, f, bupper, blower, sense=0)``
                   + ``solve()`` per row, cold
  proxsuite        ``proxsuite.proxqp.dense.QP`` set up once, ``update`` + ``solve``, cold
                   (``NO_INITIAL_GUESS``), eps_abs = 1e-9
  piqp             ``piqp.DenseSolver`` set up once, ``update`` + ``solve``, eps_abs = 1e-9
  clarabel         ``clarabel.DefaultSolver`` built per row (its Python API), gap and
                   feasibility tolerances 1e-10: the reference solution

Rows are drawn as ``benchmarks/mpc_solve.py`` draws them (cart pendulum operating range,
every 5th row falling so that |u| <= 7 is active, actions = policy + N(0, 0.3^2),
theta = theta0 + N(0, 0.02^2), theta_c ~ U(0, 0.5)). Times per problem at B = 1 (one
row per call) and B = 27 (27 rows per call, row by row inside for the compiled
solvers), medians over rounds in which the solvers are interleaved; "inner" is the
solve time the library reports itself (the rest is the Python around it); iterations;
the largest difference of w and of the objective against the reference (Clarabel's
solution polished: the KKT system on its active set solved exactly). Then B = 64 and
256 (the 64 rows 4 times) for the torch IPM, DAQP and proxsuite.

Then warm-start sequences, solved one problem per call as one agent would, cold and
warm-started from the previous solve (DAQP: ``dual_start`` = previous multipliers, or
``sense`` flags of the previous active set, and a Model that keeps its active set;
proxsuite: ``WARM_START_WITH_PREVIOUS_RESULT``; a DAQP Model with only f and the bounds
updated, valid because H depends on theta only and theta is fixed here): the Q problems
of two closed-loop runs of the true RK4 plant (from the task's s0 and from a falling
state; actions = policy + N(0, 0.3^2)), where bounds are rarely active, and an action
sweep a = 4 .. 7 at a falling state, where every problem has 1-4 active bounds.

Run:  python benchmarks/qp_solvers.py [--threads 1]     (0.5-2 minutes on 2 cores)
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import clarabel
import daqp
import numpy as np
import piqp
import proxsuite
import scipy.sparse as sp
import torch
from mpc_solve import make_batch  # this script's folder is on sys.path when run as a script

from torch_mpcrl.envs import make
from torch_mpcrl.mpc import MPC, MPCSolveError
from torch_mpcrl.mpc.layer import cvxpy_layer
from torch_mpcrl.qp import solve_reduced

U_MAX = 7.0
N_ROWS = 64
BATCH = 27
ROUNDS_B1, ROUNDS_B27, ROUNDS_BIG = 5, 15, 7
TRAJ_STEPS = 100
ROUNDS_TRAJ = 3
TOL_IPM, ITER_IPM = 1e-10, 60


# ---------------------------------------------------------------- the reduced QPs of the layer
class _Recorded(Exception):
    """Raised by the recorder to stop the layer call once its solver inputs are recorded."""


class ReducedQP:
    """The reduced QPs (H, g, h) that the native layer's solver builds for given (s, a, theta) rows."""

    def __init__(self, mpc) -> None:
        self.mpc = mpc
        layer, _ = cvxpy_layer(mpc, True)
        self.solver = layer.ctx.solver
        for attr in ("_structure", "_reduce", "solve_torch_batch"):
            if not hasattr(self.solver, attr):
                raise RuntimeError(
                    f"the Q layer's solver {type(self.solver).__name__} has no {attr}: "
                    "this benchmark reads NativeQP's null-space reduction"
                )
        self.st = self.solver._structure(layer.ctx.cone_dims, torch.float64, torch.device("cpu"))
        G = self.st.G.numpy()
        # pair the one-sided rows G_i w <= h_i, G_j = -G_i into lo <= C w <= up
        used, up_rows, lo_rows, single = set(), [], [], []
        for i in range(G.shape[0]):
            if i in used:
                continue
            j = next((j for j in range(i + 1, G.shape[0]) if j not in used and np.array_equal(G[j], -G[i])), None)
            if j is None:
                single.append(i)
            else:
                up_rows.append(i), lo_rows.append(j), used.update((i, j))
        self.up_rows = torch.tensor(up_rows + single, dtype=torch.long)
        self.lo_rows = torch.tensor(lo_rows, dtype=torch.long)
        self.n_single = len(single)
        self.G = self.st.G  # (k, d) torch, one-sided
        self.C = np.ascontiguousarray(G[up_rows + single])  # (m, d) two-sided rows
        self.C_f = np.asfortranarray(self.C)
        self.d, self.m = G.shape[1], self.C.shape[0]

    def __call__(self, s, a, theta):
        """(H (B, d, d), g (B, d), h (B, k)) of Q_theta(s, a) for every row.

        The layer's solver is replaced for one call by a recorder of its inputs that stops
        the call before solving, so rows the layer's own solver cannot solve are read too.
        """
        rec = {}

        def spy(P, q, A, *args):
            rec["PqA"] = (P, q, A)
            raise _Recorded

        self.solver.solve_torch_batch = spy
        try:
            with torch.no_grad():
                self.mpc.q_value(s, a, theta=theta)
        except (_Recorded, MPCSolveError):
            pass
        finally:
            del self.solver.solve_torch_batch
        if "PqA" not in rec:
            raise RuntimeError("the Q layer did not call its solver's solve_torch_batch")
        with torch.no_grad():
            H, g, h_all, _, _ = self.solver._reduce(self.st, *rec["PqA"])
        return H.contiguous(), g.contiguous(), h_all[:, self.st.keep].contiguous()

    def bounds(self, h):
        """(lo, up) (B, m) numpy of the two-sided rows."""
        up = h[:, self.up_rows]
        lo = torch.cat([-h[:, self.lo_rows], up.new_full((h.shape[0], self.n_single), -np.inf)], 1)
        return lo.numpy(), up.numpy()


# ------------------------------------------------------------------------------------ solvers
class Solver:
    """A core: ``solve(H, g, h) -> (w, iterations, inner seconds)`` for a batch of torch rows."""

    name = ""
    warm = False

    def __init__(self, qp: ReducedQP) -> None:
        self.qp = qp

    def solve(self, H, g, h):
        lo, up = self.qp.bounds(h)
        Hn, gn = H.numpy(), g.numpy()
        w = np.empty((H.shape[0], self.qp.d))
        its, inner = np.empty(H.shape[0], dtype=int), 0.0
        for i in range(H.shape[0]):
            w[i], its[i], t = self.row(Hn[i], gn[i], lo[i], up[i])
            inner += t
        return torch.from_numpy(w), its, inner

    def row(self, H, g, lo, up):
        raise NotImplementedError


class TorchIPM(Solver):
    name = "torch IPM (current)"

    def solve(self, H, g, h):
        w, z, s, code, it = solve_reduced(H, g, self.qp.G, h, TOL_IPM, ITER_IPM)
        ok = code == 0  # STATUS[0] == "solved"
        if not bool(ok.all()):
            raise RuntimeError("torch IPM did not converge")
        return w, np.full(H.shape[0], it), float("nan")


class DaqpSolve(Solver):
    name = "daqp.solve"

    def __init__(self, qp, warm: str | None = None):
        super().__init__(qp)
        self.warm, self.lam = warm, None
        if warm:
            self.name = f"daqp.solve, {warm}"

    def row(self, H, g, lo, up):
        kw = {}
        if self.warm == "dual_start" and self.lam is not None:
            kw = {"dual_start": self.lam}
        elif self.warm == "sense" and self.lam is not None:  # DAQP's flags: 1 active, +2 at the lower bound
            kw = {"sense": np.where(self.lam > 0, 1, np.where(self.lam < 0, 3, 0)).astype(np.int32)}
        x, _, flag, info = daqp.solve(H, g, self.qp.C, up, lo, **kw)
        if flag < 1:
            raise RuntimeError(f"DAQP exit flag {flag}")
        self.lam = info["lam"]
        return x, info["iterations"], info["solve_time"] + info["setup_time"]


class DaqpModel(Solver):
    name = "daqp.Model"

    def __init__(self, qp, warm=False, fixed_H=False):
        super().__init__(qp)
        self.warm, self.fixed_H, self.model = warm, fixed_H, None
        self.zero = np.zeros(qp.m, dtype=np.int32)
        if fixed_H:
            self.name = "daqp.Model, f+b update"
        elif warm:
            self.name = "daqp.Model, warm"

    def row(self, H, g, lo, up):
        t0 = 0.0
        if self.model is None:
            self.model = daqp.Model()
            flag, t0 = self.model.setup(H.copy(), g, self.qp.C, up, lo)
            if flag < 0:
                raise RuntimeError(f"DAQP setup flag {flag}")
        elif self.fixed_H:  # H unchanged (theta fixed): only the linear term and the bounds
            self.model.update(f=g, bupper=up, blower=lo)
        elif self.warm:
            self.model.update(H=H, f=g, bupper=up, blower=lo)
        else:
            self.model.update(H=H, f=g, bupper=up, blower=lo, sense=self.zero)
        x, _, flag, info = self.model.solve()
        if flag < 1:
            raise RuntimeError(f"DAQP exit flag {flag}")
        return x, info["iterations"], info["solve_time"] + t0


class Proxsuite(Solver):
    name = "proxsuite dense"

    def __init__(self, qp, warm=False):
        super().__init__(qp)
        self.warm, self.qpo = warm, None
        if warm:
            self.name = "proxsuite, warm"

    def row(self, H, g, lo, up):
        if self.qpo is None:
            self.qpo = proxsuite.proxqp.dense.QP(self.qp.d, 0, self.qp.m)
            st = self.qpo.settings
            st.eps_abs, st.eps_rel, st.verbose, st.compute_timings = 1e-9, 0.0, False, True
            st.initial_guess = proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS
            self.qpo.init(H, g, None, None, self.qp.C, lo, up)
            self.qpo.solve()
            if self.warm:  # (set before the first solve, proxsuite 0.8 crashes: no previous result)
                st.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        else:
            self.qpo.update(H=H, g=g, l=lo, u=up)
            self.qpo.solve()
        info = self.qpo.results.info
        if info.status != proxsuite.proxqp.PROXQP_SOLVED:
            raise RuntimeError(f"proxsuite status {info.status}")
        return self.qpo.results.x.copy(), info.iter, 1e-6 * info.solve_time


class Piqp(Solver):
    name = "piqp dense"

    def __init__(self, qp):
        super().__init__(qp)
        self.s = None

    def row(self, H, g, lo, up):
        Ht = H.T  # H is symmetric: its transpose is the F-ordered array piqp wants, no copy
        if self.s is None:
            self.s = piqp.DenseSolver()
            self.s.settings.eps_abs, self.s.settings.eps_rel = 1e-9, 0.0
            self.s.settings.compute_timings = True
            self.s.setup(Ht, g, None, None, self.qp.C_f, lo, up)
        else:
            self.s.update(P=Ht, c=g, h_l=lo, h_u=up)
        status = self.s.solve()
        if status != piqp.PIQP_SOLVED:
            raise RuntimeError(f"piqp status {status}")
        r = self.s.result
        return r.x.copy(), r.info.iter, r.info.run_time


class Clarabel(Solver):
    name = "clarabel (reference)"

    def __init__(self, qp):
        super().__init__(qp)
        st = clarabel.DefaultSettings()
        st.verbose = False
        st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-10
        self.settings = st
        self.A = sp.csc_matrix(np.vstack([qp.C, -qp.C]))
        self.cones = [clarabel.NonnegativeConeT(2 * qp.m)]

    def row(self, H, g, lo, up):
        b = np.concatenate([up, -lo])
        keep = np.isfinite(b)
        A, b = (self.A, b) if keep.all() else (self.A[keep], b[keep])
        cones = self.cones if keep.all() else [clarabel.NonnegativeConeT(int(keep.sum()))]
        sol = clarabel.DefaultSolver(sp.csc_matrix(np.triu(H)), g, A, b, cones, self.settings).solve()
        if sol.status != clarabel.SolverStatus.Solved:
            raise RuntimeError(f"Clarabel status {sol.status}")
        z = np.zeros(2 * self.qp.m)
        z[keep] = sol.z
        self.last_z = z
        return np.asarray(sol.x), sol.iterations, sol.solve_time


def reference(qp: ReducedQP, H, g, h):
    """Clarabel's solutions, polished: the KKT system on Clarabel's active set solved exactly.

    Returns (w (B, d), active (B,) number of active two-sided rows). The polished w is
    checked to be primal feasible with multipliers of the right sign (else Clarabel's w is kept).
    """
    cl, (lo, up) = Clarabel(qp), qp.bounds(h)
    Hn, gn, C, m = H.numpy(), g.numpy(), qp.C, qp.m
    W, n_act = np.empty((H.shape[0], qp.d)), np.zeros(H.shape[0], dtype=int)
    for i in range(H.shape[0]):
        x, _, _ = cl.row(Hn[i], gn[i], lo[i], up[i])
        z_up, z_lo = cl.last_z[:m], cl.last_z[m:]
        act_up, act_lo = z_up > 1e-7 * (1 + z_up.max()), z_lo > 1e-7 * (1 + z_lo.max())
        rows = np.concatenate([C[act_up], -C[act_lo]])
        rhs = np.concatenate([up[i][act_up], -lo[i][act_lo]])
        k = rows.shape[0]
        K = np.block([[Hn[i], rows.T], [rows, np.zeros((k, k))]])
        sol = np.linalg.solve(K, np.concatenate([-gn[i], rhs]))
        w, y = sol[: qp.d], sol[qp.d :]
        ok = (C @ w <= up[i] + 1e-9).all() and (C @ w >= lo[i] - 1e-9).all() and (y >= -1e-9).all()
        W[i], n_act[i] = (w if ok else x), k
    return torch.from_numpy(W), n_act


# ----------------------------------------------------------------------------------- the rows
def draw_rows(task, n: int, gen: torch.Generator):
    """n realistic (s, a, theta) rows of the cart pendulum, every 5th falling: mpc_solve.py's rows."""
    return make_batch(task, task.mpc, n, gen, falling_every=5)


def trajectory(task, s0, steps: int, gen: torch.Generator):
    """Consecutive (s, a) of one closed-loop run of the true plant from s0: a = policy + N(0, 0.3^2)
    (clipped), theta = theta0 with theta_c = 0.3, fixed."""
    mpc = task.mpc
    th = task.theta0.clone()
    th[-1] = 0.3
    s = torch.tensor([s0], dtype=torch.float64)
    S, A = [], []
    with torch.no_grad():
        for _ in range(steps):
            a = mpc.policy(s, theta=th)
            a = (a + 0.3 * torch.randn(a.shape, generator=gen, dtype=torch.float64)).clamp(-U_MAX, U_MAX)
            S.append(s[0]), A.append(a[0])
            s = task.step(s, a)
    return torch.stack(S), torch.stack(A), th.expand(steps, -1).contiguous()


def objective(H, g, w):
    return 0.5 * torch.einsum("bi,bij,bj->b", w, H, w) + (g * w).sum(1)


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


# --------------------------------------------------------------------------------------- main
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    load0 = os.getloadavg()
    task = make("cartpole")
    m0 = task.mpc  # the same MPC on the layer path, whose NativeQP exposes the reduced QP it solves
    qp = ReducedQP(
        MPC(
            *task.prediction_model(),
            horizon=task.horizon,
            cost=task.cost,
            theta0=task.theta0,
            gamma=task.gamma,
            u_min=m0._u_bounds[0],
            u_max=m0._u_bounds[1],
            backend="native-layer",
        )
    )
    gen = torch.Generator().manual_seed(0)
    s, a, th = draw_rows(task, N_ROWS, gen)
    H, g, h = qp(s, a, th)
    cond = torch.linalg.cond(H).max().item()
    print(
        f"cart pendulum Q problem (N = {task.horizon}) reduced by NativeQP: {qp.d} variables, "
        f"{qp.m} two-sided rows ({qp.G.shape[0]} one-sided), cond(H) <= {cond:.2g}; {N_ROWS} rows; "
        f"torch threads = {torch.get_num_threads()}"
    )
    print(
        f"versions: daqp {daqp_version()}, proxsuite {proxsuite.__version__}, piqp {piqp.__version__}, "
        f"clarabel {clarabel.__version__}, torch {torch.__version__}"
    )
    print(f"load average at start: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f} ({os.cpu_count()} cpus)")

    w_ref, n_act = reference(qp, H, g, h)
    obj_ref = objective(H, g, w_ref)
    print(
        f"rows with an active bound |u_k| = 7 (k >= 1) at the solution: {int((n_act > 0).sum())}/{N_ROWS} "
        f"(up to {n_act.max()} active rows); reference = Clarabel polished on its active set"
    )

    solvers = [TorchIPM(qp), DaqpSolve(qp), DaqpModel(qp), Proxsuite(qp), Piqp(qp), Clarabel(qp)]
    # accuracy and iterations on all rows (also the warm-up)
    acc = {}
    for sv in solvers:
        w, its, _ = sv.solve(H, g, h)
        acc[sv.name] = (
            (w - w_ref).abs().max().item(),
            ((objective(H, g, w) - obj_ref).abs() / (1 + obj_ref.abs())).max().item(),
            int(np.median(its)),
            int(its.max()),
        )
    # B = 1: every row alone, interleaved solver by solver; B = 27: two fixed batches
    t1 = {sv.name: [] for sv in solvers}
    t27 = {sv.name: [] for sv in solvers}
    inner27 = {sv.name: [] for sv in solvers}
    for r in range(ROUNDS_B1):
        for i in range(N_ROWS):
            for sv in solvers[r % len(solvers) :] + solvers[: r % len(solvers)]:
                t1[sv.name].append(timed(lambda: sv.solve(H[i : i + 1], g[i : i + 1], h[i : i + 1]))[0])
    batches = [slice(0, BATCH), slice(BATCH, 2 * BATCH)]
    for r in range(ROUNDS_B27):
        b = batches[r % 2]
        for sv in solvers[r % len(solvers) :] + solvers[: r % len(solvers)]:
            t, (_, _, inner) = timed(lambda: sv.solve(H[b], g[b], h[b]))
            t27[sv.name].append(t / BATCH)
            inner27[sv.name].append(inner / BATCH)
    print(
        f"\nrandom rows, ms per problem (median; B = 1: {ROUNDS_B1} x {N_ROWS} calls, B = {BATCH}: "
        f"{ROUNDS_B27} calls); inner = the library's own solve time per problem (B = {BATCH})"
    )
    print(
        f"{'solver':<24} {'B=1 ms':>8} {'B=27 ms':>8} {'inner ms':>9} {'IPM/this B=1':>12} {'B=27':>6} "
        f"{'iter med/max':>12} {'max|w-w_ref|':>12} {'obj rel':>8}"
    )
    ipm1, ipm27 = statistics.median(t1[solvers[0].name]), statistics.median(t27[solvers[0].name])
    for sv in solvers:
        m1, m27 = statistics.median(t1[sv.name]), statistics.median(t27[sv.name])
        inner = statistics.median(inner27[sv.name])
        dw, dobj, itm, itx = acc[sv.name]
        print(
            f"{sv.name:<24} {1e3 * m1:>8.3f} {1e3 * m27:>8.3f} {1e3 * inner:>9.3f} {ipm1 / m1:>11.1f}x "
            f"{ipm27 / m27:>5.1f}x {f'{itm}/{itx}':>12} {dw:>12.1e} {dobj:>8.1e}"
        )
    print(
        "(torch IPM: iterations of the batch, 0 when every row is solved in closed form; daqp.Model's inner "
        "time is solve() only, without the refactorisation in update())"
    )

    # larger batches: where does the batched torch IPM catch up with a row loop over DAQP?
    big = {64: (H, g, h), 256: (H.repeat(4, 1, 1), g.repeat(4, 1), h.repeat(4, 1))}  # 256: the 64 rows 4 times
    few = [solvers[0], solvers[1], solvers[2], solvers[3]]
    tb = {(B, sv.name): [] for B in big for sv in few}
    for r in range(ROUNDS_BIG):
        for B, (Hb, gb, hb) in big.items():
            for sv in few[r % len(few) :] + few[: r % len(few)]:
                tb[B, sv.name].append(timed(lambda: sv.solve(Hb, gb, hb))[0] / B)
    print(f"\nlarger batches, ms per problem (median of {ROUNDS_BIG} calls; B = 256 is the 64 rows 4 times)")
    print(f"{'solver':<24} " + " ".join(f"{f'B={B} ms':>10} {'IPM/this':>8}" for B in big))
    for sv in few:
        cells = []
        for B in big:
            m, base = statistics.median(tb[B, sv.name]), statistics.median(tb[B, few[0].name])
            cells.append(f"{1e3 * m:>10.3f} {base / m:>7.1f}x")
        print(f"{sv.name:<24} " + " ".join(cells))

    # warm-start sequences: one agent's consecutive Q problems, one problem per call
    makers = [
        lambda: TorchIPM(qp),
        lambda: DaqpSolve(qp),
        lambda: DaqpSolve(qp, warm="dual_start"),
        lambda: DaqpSolve(qp, warm="sense"),
        lambda: DaqpModel(qp),
        lambda: DaqpModel(qp, warm=True),
        lambda: DaqpModel(qp, fixed_H=True),
        lambda: Proxsuite(qp),
        lambda: Proxsuite(qp, warm=True),
        lambda: Piqp(qp),
        lambda: Clarabel(qp),
    ]
    names = [mk().name for mk in makers]
    th_sweep = task.theta0.clone()
    th_sweep[-1] = 0.3
    sequences = [
        (
            "closed loop from the task's start s0 = [-1.15, 0, 0, 0]",
            *trajectory(task, [-1.15, 0.0, 0.0, 0.0], TRAJ_STEPS, gen),
        ),
        (
            "closed loop from a falling start [0, 0, 0.15, 0.6]",
            *trajectory(task, [0.0, 0.0, 0.15, 0.6], TRAJ_STEPS, gen),
        ),
        (
            "action sweep a = 4 .. 7 at the falling state [0, 0, 0.13, 0.5]",
            torch.tensor([[0.0, 0.0, 0.13, 0.5]], dtype=torch.float64).expand(TRAJ_STEPS, -1),
            torch.linspace(4.0, 7.0, TRAJ_STEPS, dtype=torch.float64)[:, None],
            th_sweep.expand(TRAJ_STEPS, -1),
        ),
    ]
    for label, S, A, TH in sequences:
        Ht, gt, ht = qp(S, A, TH.contiguous())
        w_ref, n_act = reference(qp, Ht, gt, ht)
        print(
            f"\nwarm-start sequence, {label}: {TRAJ_STEPS} consecutive Q problems (theta fixed), "
            f"{int((n_act > 0).sum())} with an active bound, "
            f"{int((n_act[1:] != n_act[:-1]).sum())} changes of the number of active rows"
        )
        ts, res = {n: [] for n in names}, {}
        for r in range(ROUNDS_TRAJ):
            for mk in makers[r % len(makers) :] + makers[: r % len(makers)]:
                sv = mk()  # fresh state: the warm ones start cold at step 0
                w, its, per = np.empty((TRAJ_STEPS, qp.d)), [], []
                for k in range(TRAJ_STEPS):
                    t, (wk, itk, _) = timed(lambda: sv.solve(Ht[k : k + 1], gt[k : k + 1], ht[k : k + 1]))
                    per.append(t)
                    w[k] = wk[0].numpy()
                    its.append(int(itk[0]))
                ts[sv.name].append(statistics.median(per))
                res[sv.name] = (np.abs(w - w_ref.numpy()).max(), np.mean(its), max(its))
        print(f"{'solver':<24} {'ms/problem':>10} {'IPM/this':>8} {'iter mean/max':>14} {'max|w-w_ref|':>12}")
        base = statistics.median(ts[names[0]])
        for n in names:
            m = statistics.median(ts[n])
            dw, im, ix = res[n]
            print(f"{n:<24} {1e3 * m:>10.3f} {base / m:>7.1f}x {f'{im:.2f}/{ix}':>14} {dw:>12.1e}")
    load1 = os.getloadavg()
    print(f"\nload average at end: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")


def daqp_version() -> str:
    from importlib.metadata import version

    return version("daqp")


if __name__ == "__main__":
    main()
