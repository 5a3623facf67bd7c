"""A native batched QP backend for cvxpylayers, and the reduced-QP solvers of the MPC.

cvxpylayers canonicalises a DPP problem once into the cone program

    minimise    1/2 x' P x + q' x
    subject to  A_eq x + b_eq  = 0        (zero cone)
                A_in x + b_in >= 0        (nonnegative cone)

and, per call, only evaluates the numbers P, q, [A|b] from the parameters.
For the MPCs of this project the constraint matrix A is constant (theta reaches
P and q, the state and action reach b), so :class:`NativeQP` eliminates the
equalities once, in :meth:`NativeQP.setup`, with an orthonormal null-space basis
Z of A_eq (an SVD: classical condensing in input
coordinates is useless for the unstable cart pendulum), x = x_p(b_eq) + Z w.
What is left is a small dense QP in w,

    minimise    1/2 w' H w + g' w     subject to  G w <= h,
    H = Z' P Z,  g = Z' (P x_p + q),  G = -A_in Z,  h = A_in x_p + b_in,

solved for the whole batch at once by a primal-dual interior-point method
(Mehrotra predictor-corrector) in torch. Rows it does not solve (a singular H,
optima that are not unique, infeasible or unbounded problems) go to a
proximal-point rescue that solves them or certifies infeasibility (a Farkas
vector) or unboundedness (a ray); see :class:`NativeQP`. The backward pass
differentiates the KKT conditions of the reduced QP exactly (implicit function
theorem, as in OptNet) and lets autograd carry the result through the
elimination, so the gradients w.r.t. P, q and b are exact up to the solver
tolerance.

Use it as ``CvxpyLayer(problem, parameters, variables, solver=NativeQP())``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse
import torch
from torch_mpcrl._cvxpylayers import SolverInterface

__all__ = ["NativeQP", "QPSolveError"]


class QPSolveError(RuntimeError):
    """A QP of the batch was not solved.

    Attributes
    ----------
    rows : list[int]
        Batch rows that failed.
    status : list[str]
        One status per failed row:

        - ``"infeasible"``: no point satisfies the constraints. Certified by the
          equalities alone (inconsistent, or fixing a variable outside an
          inequality) or by a Farkas vector y >= 0 with G'y = 0, h'y < 0 of the
          reduced inequalities G w <= h.
        - ``"unbounded"``: the objective decreases without bound on the feasible
          set. Certified by a feasible point and a ray d with H d = 0, G d <= 0,
          g'd < 0 of the reduced QP (or, without inequalities, by g having a
          component in the null space of H).
        - ``"max_iter"``: neither solved to tolerance nor certified infeasible or
          unbounded within the iteration limits.
        - ``"non_finite"``: the problem data of the row contain NaN or inf.
        - ``"not_positive_definite"``: raised by the active-set solves of
          :mod:`torch_mpcrl.mpc`, which need a positive definite reduced Hessian.
    """

    def __init__(self, rows: list[int], status: list[str], detail: str = "") -> None:
        self.rows = rows
        self.status = status
        shown = ", ".join(f"{r} ({s})" for r, s in list(zip(rows, status))[:10])
        more = "" if len(rows) <= 10 else f" and {len(rows) - 10} more"
        super().__init__(f"QP not solved in batch rows {shown}{more}. {detail}".strip())


@dataclass
class _Structure:
    """Constant data of one canonical problem, computed once in ``setup``."""

    n: int  # primal variables
    m_eq: int
    m_in: int
    P_rows: torch.Tensor  # (nnz_P,) row index of each P value
    P_cols: torch.Tensor  # (nnz_P,) column index
    P_mirror: torch.Tensor  # (nnz_P,) bool: value also stands at (col, row) (triu storage)
    b_pos: torch.Tensor  # positions in the [A|b] value vector that hold b
    b_rows: torch.Tensor  # the rows of b they fill
    A_in: torch.Tensor  # (m_in, n)
    Z: torch.Tensor  # (n, d) orthonormal basis of null(A_eq)
    Yb: torch.Tensor  # (n, nb) columns of the pseudo-inverse Y of A_eq at the rows b can fill
    b_eq_pos: torch.Tensor  # positions in the [A|b] values of those b entries
    A_in_Yb: torch.Tensor  # (m_in, nb): A_in x_p = -A_in_Yb b
    b_in_pos: torch.Tensor  # positions in the [A|b] values of the inequality b entries
    b_in_rows: torch.Tensor  # their rows among the inequalities
    Y_dual: torch.Tensor  # (n, k_eq) columns of Y for the equality duals the layer returns
    dual_rows: torch.Tensor  # (k_eq,) those equality rows
    A_eq: torch.Tensor  # (m_eq, n)
    P_basis: torch.Tensor  # (nnz_P, r) orthonormal basis of the values P can take
    T: torch.Tensor  # (r, d*d): H = (P_values @ P_basis) @ T
    check_eq: bool  # A_eq is rank deficient: consistency of the equalities must be checked
    G: torch.Tensor  # (k, d) rows of -A_in Z that are not identically zero
    keep: torch.Tensor  # (k,) indices of those rows in A_in
    fixed: torch.Tensor  # (m_in - k,) indices of rows that the equalities fix

    def to(self, dtype: torch.dtype, device: torch.device) -> "_Structure":
        """A copy with the floating tensors in ``dtype`` and every tensor on ``device``."""
        fields = {f: (v.to(device=device, dtype=dtype) if v.is_floating_point() else v.to(device))
                  if isinstance(v, torch.Tensor) else v for f, v in vars(self).items()}
        return _Structure(**fields)


class _LayerStructure:
    """The structure of one layer's problem and its copies per (dtype, device).

    ``NativeQP.setup`` attaches one to the layer's own copy of the cone
    dimensions, the object cvxpylayers hands back to every solve of that layer;
    so the structure travels with the layer, and one solver instance serves any
    number of layers.
    """

    def __init__(self, base: _Structure) -> None:
        self.base = base
        self.copies: dict[tuple[torch.dtype, torch.device], _Structure] = {}

    def get(self, dtype: torch.dtype, device: torch.device) -> _Structure:
        key = (dtype, device)
        if key not in self.copies:
            self.copies[key] = self.base.to(dtype, device)
        return self.copies[key]


_STRUCTURE_ATTR = "_torch_mpcrl_native_qp"


class NativeQP(SolverInterface):
    """Batched dense interior-point QP solver, plugged into ``CvxpyLayer``.

    Scope: problems whose canonical form has only equality and nonnegativity
    cones (QPs and LPs, with or without constraints) and whose constraint
    matrix does not depend on the layer's parameters (parameters may enter P,
    q and b). In that scope every batch row is either solved (primal and duals
    satisfy the KKT conditions to ``tol``) or raises :class:`QPSolveError` with
    a status per failed row; numbers are never returned for an infeasible or
    unbounded row.

    How a row is solved: the equalities are eliminated once (a null-space
    basis); a row whose unconstrained minimiser satisfies the inequalities is
    solved in closed form; the others go to a Mehrotra interior-point method.
    Rows that it does not solve (a singular reduced Hessian with a free
    direction, a bounded problem whose optimal set is unbounded, an infeasible
    or unbounded problem) go to a proximal-point method: interior-point solves
    of min f(w) + rho/2 ||w - w_k||^2, which are strongly convex and converge to
    an optimum of f whenever one exists; each iterate is polished exactly on its
    active set, and a row counts as solved only if the KKT conditions of the
    original problem hold to ``tol``. A row is reported ``"unbounded"`` only
    with a feasible point and a verified ray (H d = 0, G d <= 0, g'd < 0; found
    by a small QP on the null space of H) and ``"infeasible"`` only with a
    verified Farkas vector (y >= 0, G'y = 0, h'y < 0; found by a small QP on the
    null space of G'), both checked to a relative accuracy of 1e-8. This extra
    work runs only for the rows that the interior-point method did not solve.
    Solutions that are not unique (an LP with a face of optima, a free variable
    without cost) are one optimum, not necessarily the one Clarabel returns; the
    gradients are then those of the minimum-norm solution of the KKT system.

    One instance may be shared by several layers: the structure computed in
    :meth:`setup` is kept per layer.

    Parameters
    ----------
    tol : float
        Stopping tolerance on the scaled primal and dual residuals and the
        duality gap of every batch row.
    max_iter : int
        Iterations of one interior-point solve before it is declared failed
        (the proximal-point rescue runs several such solves).

    Raises
    ------
    ValueError
        From ``CvxpyLayer(...)`` if the problem has other cones or a
        parameter-dependent constraint matrix; from a solve given cone
        dimensions of a problem this solver was not set up for.
    QPSolveError
        From a forward call if a row is infeasible, unbounded, has non-finite
        data, or is not solved within the iteration limits (status per row).

    Examples
    --------
    >>> import cvxpy as cp, torch
    >>> from cvxpylayers.torch import CvxpyLayer
    >>> x = cp.Variable(2); q = cp.Parameter(2)
    >>> prob = cp.Problem(cp.Minimize(cp.sum_squares(x) + q @ x), [x >= -1])
    >>> layer = CvxpyLayer(prob, [q], [x], solver=NativeQP())
    >>> (sol,) = layer(torch.tensor([[4.0, 0.0], [0.0, 1.0]], dtype=torch.float64))
    >>> sol.shape
    torch.Size([2, 2])
    """

    canon_solver = "CLARABEL"
    supports_quad_obj = True

    def __init__(self, tol: float = 1e-10, max_iter: int = 60) -> None:
        if not tol > 0:
            raise ValueError(f"tol must be > 0; got {tol}")
        if max_iter < 1:
            raise ValueError(f"max_iter must be >= 1; got {max_iter}")
        self.tol = float(tol)
        self.max_iter = int(max_iter)
        self.last_iterations = 0

    # ------------------------------------------------------------------ setup
    def setup(self, ctx: Any) -> None:
        """Check the problem class and eliminate the equalities once.

        The structure is stored with the layer (on its own copy of
        ``ctx.cone_dims``), not on the solver.
        """
        dims = ctx.cone_dims
        if dims.soc or dims.psd or dims.exp or dims.p3d or getattr(dims, "pnd", None):
            raise ValueError(
                "NativeQP solves QPs only (equality and nonnegative cones); "
                f"got cones {dims}. Use backend='diffcp' for this problem."
            )
        reduced = scipy.sparse.csr_array(ctx.reduced_A.reduced_mat)
        if ctx.reduced_A.problem_data_index is None:  # no constraints at all
            n = int(ctx.q.shape[0]) - 1
            indices, indptr, m = np.zeros(0, dtype=int), np.zeros(n + 2, dtype=int), 0
        else:
            indices, indptr, shape = ctx.reduced_A.problem_data_index
            indices, indptr = np.asarray(indices), np.asarray(indptr)
            m, n = int(shape[0]), int(shape[1]) - 1
        n_plus_1 = n + 1
        n_mat = int(indptr[-2])  # values before this index are entries of A, after it of b
        param_part = reduced[:n_mat, :-1]
        if param_part.nnz and np.abs(param_part.data).max() > 0:
            raise ValueError(
                "NativeQP needs a constraint matrix that does not depend on the "
                "parameters (parameters may enter the objective and the right-hand "
                "side). Use backend='diffcp' for this problem."
            )
        const = reduced[:, [-1]].toarray().ravel()
        cols = np.repeat(np.arange(n_plus_1), np.diff(indptr))
        A = np.zeros((m, n))
        A[indices[:n_mat], cols[:n_mat]] = const[:n_mat]
        m_eq = int(dims.zero)
        A_eq, A_in = A[:m_eq], A[m_eq:]
        rank = m_eq
        if m_eq:
            U, S, Vt = np.linalg.svd(A_eq)
            rank = int((S > S[0] * max(m_eq, n) * np.finfo(float).eps).sum()) if S.size else 0
            Z = Vt[rank:].T
            Y = Vt[:rank].T @ np.diag(1.0 / S[:rank]) @ U[:, :rank].T
        else:
            Z, Y = np.eye(n), np.zeros((n, 0))
        p_idx, p_ptr, _ = ctx.reduced_P.problem_data_index if ctx.reduced_P.reduced_mat is not None else (
            np.zeros(0, int), np.zeros(n + 1, int), None)
        p_idx, p_ptr = np.asarray(p_idx), np.asarray(p_ptr)
        P_rows, P_cols = p_idx, np.repeat(np.arange(len(p_ptr) - 1), np.diff(p_ptr))
        # cvxpy stores either the full symmetric P or its upper triangle.
        triu_only = bool(P_rows.size) and bool(np.all(P_rows <= P_cols))
        mirror = triu_only & (P_rows != P_cols)
        d = Z.shape[1]
        T = np.einsum("ki,kj->kij", Z[P_rows], Z[P_cols])
        T = (T + np.where(mirror[:, None, None], np.transpose(T, (0, 2, 1)), 0.0)).reshape(len(P_rows), d * d)
        # P's values are R @ params (R = reduced_P): H = P T only needs P's part in range(R)
        if ctx.reduced_P.reduced_mat is not None and len(P_rows):
            R = scipy.sparse.csr_array(ctx.reduced_P.reduced_mat).toarray()
            Ur, Sr, _ = np.linalg.svd(R, full_matrices=False)
            P_basis = Ur[:, Sr > Sr[0] * max(R.shape) * np.finfo(float).eps] if Sr.size else Ur[:, :0]
        else:
            P_basis = np.zeros((len(P_rows), 0))
        T = P_basis.T @ T
        G = -A_in @ Z
        scale = np.maximum(np.abs(A_in).max(axis=1, initial=0.0), 1.0)
        keep = np.flatnonzero(np.abs(G).max(axis=1, initial=0.0) > 1e-10 * scale)
        fixed = np.setdiff1d(np.arange(A_in.shape[0]), keep)
        b_pos = np.arange(n_mat, len(indices))
        b_rows = indices[n_mat:]
        eq_b, in_b = b_rows < m_eq, b_rows >= m_eq
        # the layer reads only some equality duals (e.g. of x_0 = s and u_0 = a): compute those
        wanted = sorted({i for v in ctx.var_recover if v.dual is not None
                         for i in range(v.dual.start, v.dual.stop) if i < m_eq})
        t = lambda a, dt=torch.float64: torch.as_tensor(np.ascontiguousarray(a), dtype=dt)  # noqa: E731
        base = _Structure(
            n=n, m_eq=m_eq, m_in=m - m_eq,
            P_rows=t(P_rows, torch.long), P_cols=t(P_cols, torch.long),
            P_mirror=t(mirror, torch.bool),
            b_pos=t(b_pos, torch.long), b_rows=t(b_rows, torch.long),
            A_in=t(A_in.reshape(m - m_eq, n)), Z=t(Z), A_eq=t(A_eq.reshape(m_eq, n)),
            Yb=t(Y[:, b_rows[eq_b]]), b_eq_pos=t(b_pos[eq_b], torch.long),
            A_in_Yb=t(A_in @ Y[:, b_rows[eq_b]]), b_in_pos=t(b_pos[in_b], torch.long),
            b_in_rows=t(b_rows[in_b] - m_eq, torch.long),
            Y_dual=t(Y[:, wanted]), dual_rows=t(np.asarray(wanted, dtype=int), torch.long),
            P_basis=t(P_basis), T=t(T), check_eq=bool(m_eq and rank < m_eq),
            G=t(G[keep].reshape(len(keep), d)), keep=t(keep, torch.long), fixed=t(fixed, torch.long),
        )
        # cvxpylayers passes ctx.cone_dims to every solve of this layer, and layers built from
        # the same cvxpy problem share that object: give the layer its own copy, carrying its
        # structure.
        own = copy.copy(dims)
        setattr(own, _STRUCTURE_ATTR, _LayerStructure(base))
        ctx.cone_dims = own

    @staticmethod
    def _structure(dims: Any, dtype: torch.dtype, device: torch.device) -> _Structure:
        held = getattr(dims, _STRUCTURE_ATTR, None)
        if not isinstance(held, _LayerStructure):
            raise ValueError(
                "NativeQP got cone dimensions of a problem it was not set up for; "
                "build the layer with CvxpyLayer(problem, parameters, variables, solver=NativeQP()), "
                "which calls NativeQP.setup(ctx), and solve through that layer."
            )
        return held.get(dtype, device)

    # ------------------------------------------------------------ reduction
    @staticmethod
    def _reduce(st: _Structure, P: torch.Tensor | None, q: torch.Tensor, A: torch.Tensor):
        """(P, q, [A|b]) values -> reduced data (H, g, h) and the particular solution x_p."""
        B = q.shape[0]
        b_eq = A[:, st.b_eq_pos]  # the entries of b_eq that can be nonzero
        x_p = -b_eq @ st.Yb.T
        d = st.Z.shape[1]
        q = q[:, : st.n]
        if P is not None and P.shape[1]:
            H = ((P @ st.P_basis) @ st.T).reshape(B, d, d)
        else:
            H = q.new_zeros(B, d, d)
        g = (NativeQP._P_times(st, P, x_p) + q) @ st.Z
        h_all = (-b_eq @ st.A_in_Yb.T).index_add(1, st.b_in_rows, A[:, st.b_in_pos])
        return H, g, h_all, x_p, q

    @staticmethod
    def _P_times(st: _Structure, P: torch.Tensor | None, x: torch.Tensor) -> torch.Tensor:
        if P is None or not P.shape[1]:
            return torch.zeros_like(x)
        out = torch.zeros_like(x).index_add(1, st.P_rows, P * x[:, st.P_cols])
        if bool(st.P_mirror.any()):
            Pm = torch.where(st.P_mirror, P, torch.zeros_like(P))
            out = out.index_add(1, st.P_cols, Pm * x[:, st.P_rows])
        return out

    # ---------------------------------------------------------------- solve
    def solve_torch_batch(self, P, q, A, dims, solver_args, needs_grad):  # noqa: D401
        """Solve the batch; see the class docstring."""
        st = self._structure(dims, q.dtype, q.device)
        tol = float(solver_args.get("tol", self.tol))
        max_iter = int(solver_args.get("max_iter", self.max_iter))
        with torch.no_grad():
            H, g, h_all, x_p, q_n = self._reduce(st, P, q, A)
            h = h_all[:, st.keep]
            w, z, s, code, self.last_iterations = _solve_reduced_status(H, g, st.G, h, tol, max_iter)
            status = [_STATUS[c] for c in code.tolist()]
            if st.fixed.numel():  # rows the equalities fix must hold on their own
                h_fixed = h_all[:, st.fixed]
                bad = (h_fixed < -1e-8 * (1 + h_fixed.abs())).any(dim=1)
                for r in torch.nonzero(bad).flatten().tolist():
                    status[r] = "infeasible"
            if st.check_eq:  # rank-deficient A_eq x + b_eq = 0 must be consistent
                x_try = x_p + w @ st.Z.T
                b_eq = A.new_zeros(q.shape[0], st.m_eq + st.m_in).index_copy(
                    1, st.b_rows, A[:, st.b_pos])[:, : st.m_eq]
                res = (x_try @ st.A_eq.T + b_eq).abs().amax(dim=1)  # (only if A_eq is rank deficient)
                bad = res > 1e-8 * (1 + b_eq.abs().amax(dim=1))
                for r in torch.nonzero(bad).flatten().tolist():
                    status[r] = "infeasible"
            failed = [r for r, s_ in enumerate(status) if s_ != "solved"]
            if failed:
                raise QPSolveError(failed, [status[r] for r in failed],
                                   f"(tol={tol:g}, max_iter={max_iter})")
            primal, dual = self._recover(st, P, q_n, x_p, w, z)
        state = (st, P, q, A, w, z, s) if needs_grad else None
        return primal, dual, state

    def _recover(self, st, P, q_n, x_p, w, z):
        """Primal x and duals [y_eq, y_in]; of y_eq only the entries the layer returns are
        computed (the others are returned as 0 and never read)."""
        x = x_p + w @ st.Z.T
        lam = z.new_zeros(z.shape[0], st.m_in).index_copy(1, st.keep, z)
        y_eq = z.new_zeros(z.shape[0], st.m_eq)
        if st.dual_rows.numel():
            # stationarity P x + q - A_eq' y_eq - A_in' y_in = 0 gives y_eq = Y' (P x + q - A_in' y_in)
            r = self._P_times(st, P, x) + q_n - lam @ st.A_in
            y_eq = y_eq.index_copy(1, st.dual_rows, r @ st.Y_dual)
        return x, torch.cat([y_eq, lam], dim=1)

    # ------------------------------------------------------------- backward
    def derivative_torch_batch(self, dprimal, ddual, saved_state):
        """Exact vector-Jacobian product through the KKT conditions."""
        if saved_state is None:
            raise RuntimeError("NativeQP: backward called on a forward run without grad")
        st, P, q, A, w, z, s = saved_state
        with torch.enable_grad():
            P_ = P.detach().requires_grad_(True) if P is not None else None
            q_ = q.detach().requires_grad_(True)
            A_ = A.detach().requires_grad_(True)
            H, g, h_all, x_p, q_n = self._reduce(st, P_, q_, A_)
            w_, z_ = _ReducedKKT.apply(H, g, st.G, h_all[:, st.keep], w, z, s)
            primal, dual = self._recover(st, P_, q_n, x_p, w_, z_)
            inputs = [t for t in (P_, q_, A_) if t is not None]
            grads = torch.autograd.grad((primal, dual), inputs, (dprimal, ddual),
                                        allow_unused=True)
        grads = [torch.zeros_like(t) if gr is None else gr for t, gr in zip(inputs, grads)]
        if P is None:
            return None, grads[0], grads[1]
        return grads[0], grads[1], grads[2]


# ----------------------------------------------------------------------------------------------
# The reduced QP  min 1/2 w'Hw + g'w  s.t.  G w <= h  (H: (B, d, d) PSD, G: (k, d) shared)
# ----------------------------------------------------------------------------------------------
_SOLVED, _MAX_ITER, _INFEASIBLE, _UNBOUNDED, _NON_FINITE = range(5)
_STATUS = ("solved", "max_iter", "infeasible", "unbounded", "non_finite")
_PIVOT_RTOL = 1e-13  # a Cholesky pivot below this (relative to max diag H) counts as singular
_NULL_RTOL = 1e-13  # an eigenvalue or singular value below d * this * the largest counts as zero
_CERT_RTOL = 1e-8  # accuracy to which rays and Farkas vectors are verified
_PROX_RHO = (1e-2, 1e-8)  # first and last proximal weight, relative to 1 + max |H_ij|
_PROX_OUTER = 12  # proximal-point iterations at most
_PROX_RAY_CHECK = 2  # after this many, rows still open are tested for a ray of descent
_GUARD = 1e-3  # rescue interior point: keep min(s o z) >= this * mean(s o z)


def _bmv(M: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def _well_conditioned(L: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
    """Rows whose Cholesky factor L has no pivot at rounding level (H numerically regular)."""
    if H.shape[-1] == 0:
        return torch.ones(H.shape[0], dtype=torch.bool, device=H.device)
    piv = L.diagonal(dim1=-2, dim2=-1) ** 2
    top = H.diagonal(dim1=-2, dim2=-1).amax(-1)
    return (piv.amin(-1) > _PIVOT_RTOL * top) & (top > 0)


def _solve_reduced(H, g, G, h, tol, max_iter):
    """min 1/2 w'Hw + g'w s.t. G w <= h for a batch: (w, z, s, converged, iterations).

    Rows whose unconstrained minimiser -H^{-1} g satisfies every inequality are
    solved exactly by it (all multipliers zero, KKT holds); only the other rows
    go to the interior-point method, whose iteration count is returned; rows it
    does not solve go to :func:`_rescue`. ``converged`` is False for rows not
    solved (:func:`_solve_reduced_status` says why).
    """
    w, z, s, code, iterations = _solve_reduced_status(H, g, G, h, tol, max_iter)
    return w, z, s, code == _SOLVED, iterations


def _solve_reduced_status(H, g, G, h, tol, max_iter):
    """As :func:`_solve_reduced`, with a status code per row instead of ``converged``.

    Codes index ``_STATUS``: solved, max_iter, infeasible, unbounded, non_finite.
    """
    B, d = g.shape
    L, info = torch.linalg.cholesky_ex(H)
    w = -torch.cholesky_solve(g.unsqueeze(-1), L).squeeze(-1)
    s = h - w @ G.T
    free = ((info == 0) & _well_conditioned(L, H) & torch.isfinite(w).all(1)
            & (s >= -tol * (1.0 + h.abs())).all(1))
    z = torch.zeros_like(s)
    code = torch.full((B,), _MAX_ITER, dtype=torch.long, device=g.device).masked_fill(free, _SOLVED)
    iterations = 0
    rows = torch.nonzero(~free).flatten()
    if rows.numel():
        H_r, g_r, h_r = H[rows], g[rows], h[rows]
        if G.shape[0]:
            w_r, z_r, s_r, (ok, iterations) = _interior_point(H_r, g_r, G, h_r, tol, max_iter)
        else:  # no inequalities and a singular H: straight to the rescue
            w_r, z_r, s_r = torch.zeros_like(g_r), z[rows], s[rows]
            ok = torch.zeros(rows.numel(), dtype=torch.bool, device=g.device)
        code_r = torch.full_like(rows, _MAX_ITER).masked_fill(ok, _SOLVED)
        bad = torch.nonzero(~ok).flatten()
        if bad.numel():
            w_b, z_b, s_b, code_b = _rescue(H_r[bad], g_r[bad], G, h_r[bad], tol, max_iter)
            w_r, z_r, s_r = w_r.index_copy(0, bad, w_b), z_r.index_copy(0, bad, z_b), s_r.index_copy(0, bad, s_b)
            code_r = code_r.index_copy(0, bad, code_b)
        w, z, s = w.index_copy(0, rows, w_r), z.index_copy(0, rows, z_r), s.index_copy(0, rows, s_r)
        code = code.index_copy(0, rows, code_r)
    return w, z, s.clamp(min=0.0), code, iterations


def _unconstrained(H, g, tol):
    """min 1/2 w'Hw + g'w without constraints, H PSD (possibly singular): (w, code).

    Cholesky where H is numerically regular; otherwise H = V diag(lambda) V' and
    w = -H^+ g (the minimum-norm minimiser). The row is unbounded (code
    ``_UNBOUNDED``) if g has a component larger than the tolerance in the null
    space of H (then d = -P_null g is a descent ray with H d = 0) or if H has a
    negative eigenvalue (a direction of negative curvature).
    """
    B, d = g.shape
    code = torch.full((B,), _SOLVED, dtype=torch.long, device=g.device)
    if d == 0:
        return g.new_zeros(B, 0), code
    L, info = torch.linalg.cholesky_ex(H)
    w = -torch.cholesky_solve(g.unsqueeze(-1), L).squeeze(-1)
    ok = (info == 0) & _well_conditioned(L, H) & torch.isfinite(w).all(1)
    rows = torch.nonzero(~ok).flatten()
    if rows.numel():
        lam, V = torch.linalg.eigh(H[rows])
        thr = _NULL_RTOL * d * lam.abs().amax(1, keepdim=True)
        gv = (g[rows].unsqueeze(1) @ V).squeeze(1)  # V'g
        pos = lam > thr
        w_r = _bmv(V, torch.where(pos, -gv / torch.where(pos, lam, torch.ones_like(lam)), torch.zeros_like(gv)))
        slope = torch.where(pos, torch.zeros_like(gv), gv.abs()).amax(1)
        unbounded = (slope > tol * (1.0 + g[rows].abs().amax(1))) | (lam < -thr).any(1)
        w = w.index_copy(0, rows, w_r)
        code = code.index_copy(0, rows, torch.where(unbounded, _UNBOUNDED, _SOLVED))
    return w, code


def _kkt_holds(H, g, G, h, w, z, s, tol):
    """Rows where (w, z, s) satisfy the KKT conditions to ``tol`` (the interior point's test)."""
    Hw = _bmv(H, w)
    r_d = Hw + g + z @ G
    r_p = w @ G.T + s - h
    gap = (s * z).sum(1)
    obj = (w * (0.5 * Hw + g)).sum(1)
    return ((r_d.abs().amax(1) <= tol * (1.0 + g.abs().amax(1)))
            & (r_p.abs().amax(1) <= tol * (1.0 + h.abs().amax(1)))
            & (gap <= tol * (1.0 + obj.abs())) & (z >= 0).all(1) & (s >= 0).all(1))


def _is_ray(H, g, G, ray, tol):
    """Rows where ``ray`` d is a verified direction of unbounded descent.

    With d scaled to |d|_inf = 1 and c = -g'd: c > 10 tol (1 + |g|_inf),
    |H d|_inf <= 1e-8 c (no curvature along d) and max(G d) <= 1e-8 max |G|
    (d stays feasible). With a feasible point w, f(w + t d) -> -inf.
    """
    n = ray.abs().amax(1)
    dn = ray / n.clamp(min=torch.finfo(ray.dtype).tiny).unsqueeze(1)
    c = -(g * dn).sum(1)
    curv = _bmv(H, dn).abs().amax(1)
    climb = (dn @ G.T).amax(1)
    return ((n > 0) & torch.isfinite(n) & (c > 10 * tol * (1.0 + g.abs().amax(1)))
            & (curv <= _CERT_RTOL * c) & (climb <= _CERT_RTOL * G.abs().amax().clamp(min=1.0)))


def _polish(H, g, G, h, w, z, s, tol):
    """Exact KKT point on the active set of an approximate solution (w, z, s), and where it holds.

    With S = {i: z_i > s_i} (Sigma its indicator), the minimum-norm correction
    (delta, z) of

        [ H          G' Sigma   ] [delta]   [-(H w + g)      ]
        [ Sigma G   -(I - Sigma)] [ z   ] = [Sigma (h - G w) ]

    (a pseudo-inverse: H may be singular, the active rows dependent) gives
    w + delta with G_S (w + delta) = h_S. Returns the polished (w, z, s) and the
    rows where they satisfy the KKT conditions to ``tol`` (:func:`_kkt_holds`).
    """
    B, d = w.shape
    k = G.shape[0]
    act = (z > s).to(w.dtype)
    K = w.new_zeros(B, d + k, d + k)
    K[:, :d, :d] = H
    K[:, :d, d:] = G.T * act.unsqueeze(1)
    K[:, d:, :d] = G * act.unsqueeze(2)
    K[:, d:, d:] = torch.diag_embed(act - 1.0)
    rhs = torch.cat([-(_bmv(H, w) + g), act * (h - w @ G.T)], dim=1)
    fine = torch.isfinite(K).all(2).all(1) & torch.isfinite(rhs).all(1)
    K = torch.where(fine[:, None, None], K, torch.eye(d + k, dtype=K.dtype, device=K.device))
    rhs = torch.where(fine[:, None], rhs, torch.zeros_like(rhs))
    Kp = torch.linalg.pinv(K, hermitian=True)
    sol = _bmv(Kp, rhs)
    sol = sol + _bmv(Kp, rhs - _bmv(K, sol))  # one step of refinement
    w_p = w + sol[:, :d]
    z_p = (sol[:, d:] * act).clamp(min=0.0)
    s_p = (h - w_p @ G.T).clamp(min=0.0)
    return w_p, z_p, s_p, fine & _kkt_holds(H, g, G, h, w_p, z_p, s_p, tol)


def _robust_ipm(H, g, G, h, tol, max_iter):
    """:func:`_mehrotra`, and for the rows it does not solve once more with the step guard."""
    w, z, s, (ok, _) = _mehrotra(H, g, G, h, tol, max_iter)
    bad = torch.nonzero(~ok).flatten()
    if bad.numel():
        Gb = G if G.dim() == 2 else G[bad]
        w_b, z_b, s_b, (ok_b, _) = _mehrotra(H[bad], g[bad], Gb, h[bad], tol, max_iter, guard=True)
        w, z, s = w.index_copy(0, bad, w_b), z.index_copy(0, bad, z_b), s.index_copy(0, bad, s_b)
        ok = ok.index_copy(0, bad, ok_b)
    return w, z, s, ok


def _descent_ray(H, g, G, tol, max_iter):
    """Rays of unbounded descent: (ray (B, d), found (B,)), ``found`` verified by :func:`_is_ray`.

    With N an orthonormal basis of the numerical null space of H (eigenvalues
    below d 1e-13 |lambda|_max), the strongly convex QP min (N'g)'t + 1/2 |t|^2
    s.t. G N t <= 0 has the solution t = 0 exactly when no d = N t with
    G d <= 0 descends (g'd < 0); otherwise d = N t is such a ray.
    """
    B, d = g.shape
    ray = torch.zeros_like(g)
    lam, V = torch.linalg.eigh(H)
    null = lam <= _NULL_RTOL * d * lam.abs().amax(1, keepdim=True)
    rank_null = null.sum(1)  # eigh sorts ascending: the null vectors come first
    for r in torch.unique(rank_null).tolist():
        rows = torch.nonzero(rank_null == r).flatten()
        if r == 0:
            continue
        N = V[rows, :, :r]
        gN = (g[rows].unsqueeze(1) @ N).squeeze(1)
        eye = torch.eye(r, dtype=g.dtype, device=g.device).expand(rows.numel(), r, r)
        t, _, _, _ = _robust_ipm(eye, gN, G @ N, g.new_zeros(rows.numel(), G.shape[0]), tol, max_iter)
        ray[rows] = _bmv(N, torch.nan_to_num(t))
    return ray, _is_ray(H, g, G, ray, tol)


def _infeasible(G, h, tol, max_iter):
    """Rows of the batch h (R, k) for which G w <= h has no solution, with a verified certificate.

    G w <= h is infeasible iff a Farkas vector y >= 0, G'y = 0, h'y < 0 exists.
    With N an orthonormal basis of null(G') (an SVD of G), the strongly convex QP
    min (N'h)'t + 1/2 |t|^2 s.t. N t >= 0 finds one as y = N t (t = 0 when there
    is none). Accepted, scaled to |y|_inf = 1 with c = -h'y, if c > 10 tol (1 + |h|_inf)
    and |G'y|_inf <= 1e-8 c.
    """
    R, k = h.shape
    U, S, _ = torch.linalg.svd(G)
    rank = int((S > _NULL_RTOL * max(G.shape) * S.max()).sum()) if S.numel() else 0
    N = U[:, rank:]  # (k, r) basis of null(G')
    r = N.shape[1]
    if r == 0:  # G has independent rows: G w <= h always has a solution
        return torch.zeros(R, dtype=torch.bool, device=h.device)
    eye = torch.eye(r, dtype=h.dtype, device=h.device).expand(R, r, r)
    t, _, _, _ = _robust_ipm(eye, h @ N, -N, torch.zeros_like(h), tol, max_iter)
    y = (torch.nan_to_num(t) @ N.T).clamp(min=0.0)
    y = y / y.amax(1, keepdim=True).clamp(min=torch.finfo(h.dtype).tiny)
    c = -(h * y).sum(1)
    return (c > 10 * tol * (1.0 + h.abs().amax(1))) & ((y @ G).abs().amax(1) <= _CERT_RTOL * c)


def _proximal(H, g, G, h, tol, max_iter, outer=_PROX_OUTER):
    """Proximal-point method for min f(w) = 1/2 w'Hw + g'w s.t. G w <= h, batched.

    w_{j+1} = argmin f(w) + rho_j/2 |w - w_j|^2 over G w <= h (w_0 = 0), each a
    strongly convex QP solved by the guarded interior point, with rho_j falling
    from 1e-2 to 1e-8 (times 1 + max |H_ij|). The iterates converge to a minimiser
    of f whenever one exists, and the active set settles; every iterate is
    polished on its active set (:func:`_polish`), and a row is solved as soon as
    the polished point satisfies the KKT conditions of the original problem.
    Rows still open after a few iterations are tested for a ray of descent
    (:func:`_descent_ray`; an iterate proves feasibility): those are unbounded.

    Returns w, z, s, code (``_SOLVED``, ``_UNBOUNDED`` or ``_MAX_ITER``) and
    ``feasible`` (B,): rows for which some subproblem was solved (a point with
    G w <= h was found).
    """
    B, d = g.shape
    k = G.shape[0]
    eye = torch.eye(d, dtype=g.dtype, device=g.device)
    scale = 1.0 + H.abs().amax((1, 2))
    w_ref = g.new_zeros(B, d)
    w_out, z_out, s_out = g.new_zeros(B, d), g.new_zeros(B, k), g.new_zeros(B, k)
    code = torch.full((B,), _MAX_ITER, dtype=torch.long, device=g.device)
    feasible = torch.zeros(B, dtype=torch.bool, device=g.device)
    act = torch.arange(B, device=g.device)
    rho_0, rho_min = _PROX_RHO
    for j in range(outer):
        if not act.numel():
            break
        rho = (max(rho_0 * 0.1 ** j, rho_min) * scale[act]).unsqueeze(1)
        H_a, g_a, h_a, ref = H[act], g[act], h[act], w_ref[act]
        # the subproblem in u = w - w_j: its tolerances scale with the data at w_j, not at 0
        u, z, s, ok = _robust_ipm(H_a + rho.unsqueeze(2) * eye, g_a + _bmv(H_a, ref), G,
                                  h_a - ref @ G.T, tol, max_iter)
        w = ref + u
        w_p, z_p, s_p, solved = _polish(H_a, g_a, G, h_a, w, z, s, tol)
        keep = solved.unsqueeze(1)
        w_out[act] = torch.where(keep, w_p, w)
        z_out[act] = torch.where(keep, z_p, z)
        s_out[act] = torch.where(keep, s_p, s)
        feasible[act] |= ok | solved
        code[act[solved]] = _SOLVED
        w_ref[act] = torch.where(ok.unsqueeze(1), w, ref)
        open_ = ok & ~solved
        if j + 1 == _PROX_RAY_CHECK and bool(open_.any()):
            sub = torch.nonzero(open_).flatten()
            _, found = _descent_ray(H_a[sub], g_a[sub], G, tol, max_iter)
            code[act[sub[found]]] = _UNBOUNDED
            open_[sub[found]] = False
        act = act[open_]
    return w_out, z_out, s_out, code, feasible


def _rescue(H, g, G, h, tol, max_iter):
    """Rows the interior-point method did not solve: solve them, or certify why not.

    Without inequalities: :func:`_unconstrained`. Otherwise :func:`_proximal`
    (solved, or unbounded with a verified ray); rows it leaves open are tested
    for infeasibility (:func:`_infeasible`), and the others once more for a ray
    (:func:`_descent_ray`), unbounded once a feasible point is known (from the
    proximal iterations, or else from min |w|^2 s.t. G w <= h). Rows with non-finite data get ``_NON_FINITE``;
    everything not settled stays ``_MAX_ITER``.

    Returns w, z, s and code (B,).
    """
    B, d = g.shape
    k = G.shape[0]
    w, z, s = g.new_zeros(B, d), g.new_zeros(B, k), g.new_zeros(B, k)
    finite = torch.isfinite(H).all(2).all(1) & torch.isfinite(g).all(1) & torch.isfinite(h).all(1)
    code = torch.full((B,), _NON_FINITE, dtype=torch.long, device=g.device)
    rows = torch.nonzero(finite).flatten()
    if not rows.numel():
        return w, z, s, code
    H, g, h = H[rows], g[rows], h[rows]
    if k == 0:
        w_r, code_r = _unconstrained(H, g, tol)
        z_r, s_r = z[rows], s[rows]
    else:
        w_r, z_r, s_r, code_r, feasible = _proximal(H, g, G, h, tol, max_iter)
        open_ = torch.nonzero(code_r == _MAX_ITER).flatten()
        if open_.numel():
            infeasible = _infeasible(G, h[open_], tol, max_iter)
            code_r[open_[infeasible]] = _INFEASIBLE
            again = open_[~infeasible]
            if again.numel():
                _, found = _descent_ray(H[again], g[again], G, tol, max_iter)
                need = again[found & ~feasible[again]]
                if need.numel():  # a ray, but no feasible point yet: min |w|^2 s.t. G w <= h
                    eye = torch.eye(d, dtype=g.dtype, device=g.device).expand(need.numel(), d, d)
                    feasible[need] = _robust_ipm(eye, torch.zeros_like(g[need]), G, h[need], tol, max_iter)[3]
                code_r[again[found & feasible[again]]] = _UNBOUNDED
    return (w.index_copy(0, rows, w_r), z.index_copy(0, rows, z_r), s.index_copy(0, rows, s_r),
            code.index_copy(0, rows, code_r))


def _interior_point(H, g, G, h, tol, max_iter):
    """Mehrotra predictor-corrector for min 1/2 w'Hw + g'w s.t. G w <= h, batched.

    Returns w (B, d), z (B, k) (duals, >= 0), s (B, k) (slacks h - G w) and
    (converged (B,) bool, iterations). Rows that have converged stop moving; the
    loop ends when every row has converged or broken down (non-finite). Without
    inequalities (k = 0) the minimiser is computed directly (:func:`_unconstrained`),
    and a row converges only if it is a true minimiser.
    """
    if G.shape[0] == 0:
        B = g.shape[0]
        w, code = _unconstrained(H, g, tol)
        ok = (code == _SOLVED) & torch.isfinite(w).all(dim=1)
        return w, g.new_zeros(B, 0), g.new_zeros(B, 0), (ok, 1)
    return _mehrotra(H, g, G, h, tol, max_iter)


def _mehrotra(H, g, G, h, tol, max_iter, guard=False):
    """The interior-point iteration of :func:`_interior_point` (k >= 1 inequalities).

    ``G`` is (k, d), shared by the batch, or (B, k, d). With ``guard`` (the
    rescue path) each step is shortened, by halving, until min(s o z) >=
    1e-3 mean(s o z) after it (a wide neighbourhood of the central path), which
    keeps a slack or multiplier from collapsing far from the solution.
    """
    B, d = g.shape
    k = G.shape[-2]
    eye = torch.eye(d, dtype=g.dtype, device=g.device)
    if G.dim() == 2:
        Gt = G.T.contiguous()
        G_w = lambda v: v @ Gt  # noqa: E731  (G v for each row)
        Gt_z = lambda v: v @ G  # noqa: E731  (G'v for each row)
    else:
        Gt = G.mT
        G_w = lambda v: _bmv(G, v)  # noqa: E731
        Gt_z = lambda v: _bmv(Gt, v)  # noqa: E731
    Gb = G.expand(B, k, d).contiguous()
    tol_d = tol * (1.0 + g.abs().amax(dim=1))
    tol_p = tol * (1.0 + h.abs().amax(dim=1))
    # start: minimiser of the objective plus a quadratic penalty on G w - h, slacks >= 1
    L0 = torch.linalg.cholesky_ex(H + Gt @ G + 1e-10 * eye)[0]
    w = torch.cholesky_solve((Gt_z(h) - g).unsqueeze(-1), L0).squeeze(-1)
    s = (h - G_w(w)).clamp(min=1.0)
    z = torch.ones_like(s)
    done = torch.zeros(B, dtype=torch.bool, device=g.device)
    halving = 0.5 ** torch.arange(30, dtype=g.dtype, device=g.device) if guard else None
    it = 0
    for it in range(1, max_iter + 1):
        Hw = (H * w.unsqueeze(1)).sum(-1)
        r_d = Hw + g + Gt_z(z)
        r_p = G_w(w) + s - h
        sz = s * z
        gap = sz.sum(dim=1)
        obj = (w * (0.5 * Hw + g)).sum(dim=1)
        done = done | ((r_d.abs().amax(1) <= tol_d) & (r_p.abs().amax(1) <= tol_p)
                       & (gap <= tol * (1.0 + obj.abs())))
        if bool((done | ~torch.isfinite(r_d).all(1) | ~torch.isfinite(gap)).all()):
            break
        D = z / s
        L, info = torch.linalg.cholesky_ex(torch.baddbmm(H, Gt * D.unsqueeze(1), Gb))
        Dr_p = D * r_p
        # predictor (affine scaling): complementarity residual r_c = s o z
        dw = torch.cholesky_solve((-r_d - Gt_z(Dr_p - z)).unsqueeze(-1), L).squeeze(-1)
        dz = D * G_w(dw) + Dr_p - z
        ds = -s - dz / D
        a_aff = 1.0 / torch.cat([-ds / s, -dz / z], dim=1).amax(dim=1).clamp(min=1.0)
        a_ = a_aff.unsqueeze(1)
        mu = gap / k
        mu_aff = ((s + a_ * ds) * (z + a_ * dz)).sum(dim=1) / k
        sigma_mu = ((mu_aff / mu).clamp(max=1.0) ** 3 * mu).unsqueeze(1)
        # corrector: r_c = s o z + ds_aff o dz_aff - sigma mu
        rc_s = z + (ds * dz - sigma_mu) / s
        dw = torch.cholesky_solve((-r_d - Gt_z(Dr_p - rc_s)).unsqueeze(-1), L).squeeze(-1)
        dz = D * G_w(dw) + Dr_p - rc_s
        ds = -(rc_s + dz) / D
        alpha = 0.99 / torch.cat([-ds / s, -dz / z], dim=1).amax(dim=1).clamp(min=0.99)
        if guard:  # the largest alpha 2^-i that stays in the neighbourhood
            a = alpha.unsqueeze(1) * halving
            prod = (s.unsqueeze(1) + a.unsqueeze(2) * ds.unsqueeze(1)) * (z.unsqueeze(1) + a.unsqueeze(2) * dz.unsqueeze(1))
            inside = prod.amin(2) >= _GUARD * prod.mean(2)
            first = torch.where(inside.any(1), inside.to(torch.int8).argmax(1), halving.numel() - 1)
            alpha = a.gather(1, first.unsqueeze(1)).squeeze(1)
        alpha = alpha.masked_fill(done, 0.0).unsqueeze(1)
        w = w + alpha * dw
        s = (s + alpha * ds).clamp(min=1e-300)
        z = (z + alpha * dz).clamp(min=1e-300)
    ok = done & torch.isfinite(w).all(1) & torch.isfinite(z).all(1)
    return w, z, s, (ok, it)


class _ReducedKKT(torch.autograd.Function):
    """Identity on the solved (w, z) whose backward is the implicit-function VJP.

    KKT of min 1/2 w'Hw + g'w s.t. Gw <= h:  H w + g + G'z = 0,  z o (G w - h) = 0.
    With the active set S (z_i > s_i at the solution, Sigma its indicator) and
    output gradients (gw, gz), solve the bordered system

        [ H          G' Sigma   ] [a]   [gw      ]
        [ Sigma G   -(I - Sigma)] [c] = [Sigma gz]

    (the limit of the interior-point Newton system, without its 1/s scaling),
    then dH = -a w',  dg = -a,  dG = -(z a' + c w'),  dh = c. Where the system is
    singular (a free direction of a non-unique optimum, dependent active rows) its
    minimum-norm solution is used.
    """

    @staticmethod
    def forward(H, g, G, h, w, z, s):  # noqa: D102
        return w.clone(), z.clone()

    @staticmethod
    def setup_context(ctx, inputs, output):  # noqa: D102
        H, g, G, h, w, z, s = inputs
        ctx.save_for_backward(H, G, w, z, s)

    @staticmethod
    def backward(ctx, gw, gz):  # noqa: D102
        H, G, w, z, s = ctx.saved_tensors
        B, d = w.shape
        k = G.shape[0]
        act = (z > s).to(H.dtype)  # (B, k)
        K = H.new_zeros(B, d + k, d + k)
        K[:, :d, :d] = H
        K[:, :d, d:] = G.T * act.unsqueeze(1)
        K[:, d:, :d] = G * act.unsqueeze(2)
        K[:, d:, d:] = torch.diag_embed(act - 1.0)
        rhs = torch.cat([gw, act * gz], dim=1).unsqueeze(-1)
        sol, info = torch.linalg.solve_ex(K, rhs)
        bad = torch.nonzero((info != 0) | ~torch.isfinite(sol).all(2).all(1)).flatten()
        if bad.numel():  # degenerate active set or free directions: minimum-norm solution
            sol = sol.index_copy(0, bad, torch.linalg.pinv(K[bad], hermitian=True) @ rhs[bad])
        a, c = sol[:, :d, 0], sol[:, d:, 0]
        dH = -a.unsqueeze(2) * w.unsqueeze(1)
        dG = -(z.unsqueeze(2) * a.unsqueeze(1) + c.unsqueeze(2) * w.unsqueeze(1)).sum(0)
        return dH, -a, dG, c, None, None, None


# ----------------------------------------------------------------------------------------------
# Warm-started active-set solves of the reduced QP (used by torch_mpcrl.mpc's structured path)
# ----------------------------------------------------------------------------------------------
def _active_order(act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of each row's active constraints, in index order, padded to the largest count.

    ``act`` (B, k) bool -> ``order`` (B, K) long and ``valid`` (B, K) bool (False on padding).
    """
    n_act = act.sum(1)
    K = int(n_act.max()) if act.shape[1] else 0
    order = torch.argsort((~act).to(torch.int8), dim=1, stable=True)[:, :K]
    return order, torch.arange(K, device=act.device) < n_act.unsqueeze(1)


def _schur_solve(L, g, G, h, act, F, f, has_eq):
    """Minimiser of 1/2 w'Hw + g'w s.t. G_S w = h_S (S = ``act``) and F w = f (rows ``has_eq``).

    H = L L' (Cholesky). Solved through the Schur complement of the KKT system on the
    active rows only: with C the stacked active rows of a batch row (padded to the
    largest count in the batch) and d their right-hand sides,

        (C H^-1 C') mu = C w_free - d,   w = w_free - H^-1 C' mu,   w_free = -H^-1 g.

    Differentiable by autograd in L, g, h and f: on a fixed active set this *is* the
    implicit-function derivative of the KKT conditions.

    Returns w (B, d), lam (B, k) (0 off the active set), nu (B, m_f) (the multipliers
    of F w = f) and ``singular`` (B,): rows whose active constraints are dependent.
    """
    B, d = g.shape
    k = G.shape[0]
    m_f = 0 if F is None else F.shape[0]
    w = -torch.cholesky_solve(g.unsqueeze(-1), L).squeeze(-1)
    lam = g.new_zeros(B, k)
    nu = g.new_zeros(B, m_f)
    singular = torch.zeros(B, dtype=torch.bool, device=g.device)
    with_eq = bool(m_f) and has_eq is not None and bool(has_eq.any())
    if not (k and bool(act.any())) and not with_eq:
        return w, lam, nu, singular
    order, valid = _active_order(act)  # the active inequality rows of each batch row, padded
    K_in = order.shape[1]
    C = G[order] * valid.unsqueeze(-1).to(g.dtype)  # (B, K_in, d)
    rhs_d = torch.gather(h, 1, order)
    if with_eq:  # then the equality rows F w = f of the rows that have them
        C = torch.cat([C, F.expand(B, m_f, d) * has_eq.to(g.dtype)[:, None, None]], 1)
        rhs_d = torch.cat([rhs_d, f], 1)
        valid = torch.cat([valid, has_eq[:, None].expand(B, m_f)], 1)
    vf = valid.to(g.dtype)
    HiCt = torch.cholesky_solve(C.mT, L)  # (B, d, K)
    M = (C @ HiCt) * (vf.unsqueeze(1) * vf.unsqueeze(2)) + torch.diag_embed(1.0 - vf)
    rhs = ((C @ w.unsqueeze(-1)).squeeze(-1) - rhs_d) * vf
    mu, info = torch.linalg.solve_ex(M, rhs.unsqueeze(-1))
    mu = mu.squeeze(-1) * vf
    singular = info != 0
    w = w - (HiCt @ mu.unsqueeze(-1)).squeeze(-1)
    if K_in:
        lam = lam.scatter_add(1, order, mu[:, :K_in])
    if with_eq:
        nu = mu[:, K_in:]
    return w, lam, nu, singular


def _solve_active_set(H, g, G, h, guess, F=None, f=None, has_eq=None, exclude=None,
                      tol=1e-10, iterations=10):
    """Warm-started primal-dual active-set method for min 1/2 w'Hw + g'w s.t. G w <= h [, F w = f].

    Starting from the active set ``guess`` (B, k) (e.g. the previous solve's), each
    iteration solves the equality-constrained QP on the current set exactly and updates
    the set the primal-dual way (Hintermueller, Ito and Kunisch 2002): violated rows in,
    rows with negative multipliers out. A row whose KKT conditions hold (feasible, all
    multipliers >= 0) is optimal, and is solved to rounding, not to a tolerance.
    ``exclude`` (B, k) marks inequality rows that the equalities make redundant (they
    stay inactive and unchecked). Rows not settled after ``iterations`` updates of the
    set come back with ``ok = False`` for another method to solve.

    Returns w, lam (B, k), nu (B, m_f), active (B, k) and ok (B,), all detached.
    """
    B, d = g.shape
    k = G.shape[0]
    L, info = torch.linalg.cholesky_ex(H)
    if bool((info != 0).any()):
        rows = torch.nonzero(info != 0).flatten().tolist()
        raise QPSolveError(rows, ["not_positive_definite"] * len(rows),
                           "the reduced Hessian is not positive definite")
    if has_eq is None:
        has_eq = torch.zeros(B, dtype=torch.bool, device=g.device)
    free = torch.ones(B, k, dtype=torch.bool, device=g.device) if exclude is None else ~exclude
    act = guess & free
    tol_p = tol * (1.0 + h.abs().amax(1, keepdim=True)) if k else None
    ok = torch.zeros(B, dtype=torch.bool, device=g.device)
    w = lam = nu = None
    for _ in range(int(iterations) + 1):  # the guess, then up to ``iterations`` updates
        w, lam, nu, singular = _schur_solve(L, g, G, h, act, F, f, has_eq)
        if k == 0:
            ok = ~singular
            break
        viol = (w @ G.T - h) > tol_p
        viol &= free & ~act
        neg = act & (lam < 0)
        ok = ~(viol.any(1) | neg.any(1) | singular)
        if bool(ok.all()):
            break
        act = torch.where(ok.unsqueeze(1), act, (act & ~neg) | viol)
    active = act if k else torch.zeros(B, 0, dtype=torch.bool, device=g.device)
    return w, lam.clamp(min=0.0), nu, active, ok


def _daqp_active_set(H, g, G, h, F=None, f=None, has_eq=None, exclude=None):
    """Active sets of min 1/2 w'Hw + g'w s.t. G w <= h [, F w = f] from DAQP, row by row (CPU).

    DAQP (a dual active-set solver in C, ``pip install daqp``) was the fastest and most
    accurate cold solver measured on this project's reduced MPC problems
    (benchmarks/README.md, "Peers and QP cores"). Only its active set is used: the
    caller re-solves each row exactly on it and checks the KKT conditions.

    Returns ``active`` (B, k) bool and ``ok`` (B,) bool; ``None`` if DAQP is missing.
    """
    try:
        import daqp
    except ImportError:
        return None
    B, k = h.shape
    m_f = 0 if F is None else F.shape[0]
    Hn, gn, hn = H.detach().cpu().numpy(), g.detach().cpu().numpy(), h.detach().cpu().numpy()
    Gn = G.detach().cpu().numpy()
    Fn = None if F is None else F.detach().cpu().numpy()
    fn = None if f is None else f.detach().cpu().numpy()
    eqn = np.zeros(B, bool) if has_eq is None else has_eq.cpu().numpy()
    exn = np.zeros((B, k), bool) if exclude is None else exclude.cpu().numpy()
    active = np.zeros((B, k), bool)
    ok = np.zeros(B, bool)
    for b in range(B):
        rows = np.flatnonzero(~exn[b])
        A_, up = Gn[rows], hn[b, rows]
        sense = np.zeros(rows.size, np.int32)
        if eqn[b] and m_f:
            A_ = np.vstack([A_, Fn])
            up = np.concatenate([up, fn[b]])
            sense = np.concatenate([sense, np.full(m_f, 5, np.int32)])  # 5: equality
        lo = np.where(sense == 5, up, -np.inf)
        _, _, flag, info = daqp.solve(Hn[b], gn[b], np.ascontiguousarray(A_), up, lo, sense)
        if flag >= 1:
            active[b, rows] = np.asarray(info["lam"])[: rows.size] > 0
            ok[b] = True
    return torch.from_numpy(active).to(h.device), torch.from_numpy(ok).to(h.device)
