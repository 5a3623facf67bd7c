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

from torch_mpcrl.qp._cvxpylayers import SolverInterface
from torch_mpcrl.qp.base import STATUS, QPSolveError, null_space
from torch_mpcrl.qp.interior import ReducedKKT, solve_reduced

__all__ = ["NativeQP"]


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

    def to(self, dtype: torch.dtype, device: torch.device) -> _Structure:
        """A copy with the floating tensors in ``dtype`` and every tensor on ``device``."""
        fields: dict[str, Any] = {
            f: (v.to(device=device, dtype=dtype) if v.is_floating_point() else v.to(device))
            if isinstance(v, torch.Tensor)
            else v
            for f, v in vars(self).items()
        }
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
            Z, Y, rank = null_space(A_eq)
        else:
            Z, Y = np.eye(n), np.zeros((n, 0))
        p_idx, p_ptr, _ = (
            ctx.reduced_P.problem_data_index
            if ctx.reduced_P.reduced_mat is not None
            else (np.zeros(0, int), np.zeros(n + 1, int), None)
        )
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
        wanted = sorted(
            {i for v in ctx.var_recover if v.dual is not None for i in range(v.dual.start, v.dual.stop) if i < m_eq}
        )
        t = lambda a, dt=torch.float64: torch.as_tensor(np.ascontiguousarray(a), dtype=dt)  # noqa: E731
        base = _Structure(
            n=n,
            m_eq=m_eq,
            m_in=m - m_eq,
            P_rows=t(P_rows, torch.long),
            P_cols=t(P_cols, torch.long),
            P_mirror=t(mirror, torch.bool),
            b_pos=t(b_pos, torch.long),
            b_rows=t(b_rows, torch.long),
            A_in=t(A_in.reshape(m - m_eq, n)),
            Z=t(Z),
            A_eq=t(A_eq.reshape(m_eq, n)),
            Yb=t(Y[:, b_rows[eq_b]]),
            b_eq_pos=t(b_pos[eq_b], torch.long),
            A_in_Yb=t(A_in @ Y[:, b_rows[eq_b]]),
            b_in_pos=t(b_pos[in_b], torch.long),
            b_in_rows=t(b_rows[in_b] - m_eq, torch.long),
            Y_dual=t(Y[:, wanted]),
            dual_rows=t(np.asarray(wanted, dtype=int), torch.long),
            P_basis=t(P_basis),
            T=t(T),
            check_eq=bool(m_eq and rank < m_eq),
            G=t(G[keep].reshape(len(keep), d)),
            keep=t(keep, torch.long),
            fixed=t(fixed, torch.long),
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
    def _reduce(
        st: _Structure, P: torch.Tensor | None, q: torch.Tensor, A: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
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
    def solve_torch_batch(
        self,
        P: torch.Tensor | None,
        q: torch.Tensor,
        A: torch.Tensor,
        dims: Any,
        solver_args: dict[str, Any],
        needs_grad: bool,
    ) -> tuple[torch.Tensor, torch.Tensor, tuple[Any, ...] | None]:  # noqa: D401
        """Solve the batch; see the class docstring."""
        st = self._structure(dims, q.dtype, q.device)
        tol = float(solver_args.get("tol", self.tol))
        max_iter = int(solver_args.get("max_iter", self.max_iter))
        with torch.no_grad():
            H, g, h_all, x_p, q_n = self._reduce(st, P, q, A)
            h = h_all[:, st.keep]
            w, z, s, code, self.last_iterations = solve_reduced(H, g, st.G, h, tol, max_iter)
            status = [STATUS[c] for c in code.tolist()]
            if st.fixed.numel():  # rows the equalities fix must hold on their own
                h_fixed = h_all[:, st.fixed]
                bad = (h_fixed < -1e-8 * (1 + h_fixed.abs())).any(dim=1)
                for r in torch.nonzero(bad).flatten().tolist():
                    status[r] = "infeasible"
            if st.check_eq:  # rank-deficient A_eq x + b_eq = 0 must be consistent
                x_try = x_p + w @ st.Z.T
                b_eq = A.new_zeros(q.shape[0], st.m_eq + st.m_in).index_copy(1, st.b_rows, A[:, st.b_pos])[:, : st.m_eq]
                res = (x_try @ st.A_eq.T + b_eq).abs().amax(dim=1)  # (only if A_eq is rank deficient)
                bad = res > 1e-8 * (1 + b_eq.abs().amax(dim=1))
                for r in torch.nonzero(bad).flatten().tolist():
                    status[r] = "infeasible"
            failed = [r for r, s_ in enumerate(status) if s_ != "solved"]
            if failed:
                raise QPSolveError(failed, [status[r] for r in failed], f"(tol={tol:g}, max_iter={max_iter})")
            primal, dual = self._recover(st, P, q_n, x_p, w, z)
        state = (st, P, q, A, w, z, s) if needs_grad else None
        return primal, dual, state

    def _recover(
        self,
        st: _Structure,
        P: torch.Tensor | None,
        q_n: torch.Tensor,
        x_p: torch.Tensor,
        w: torch.Tensor,
        z: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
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
    def derivative_torch_batch(
        self, dprimal: torch.Tensor, ddual: torch.Tensor, saved_state: tuple[Any, ...] | None
    ) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor]:
        """Exact vector-Jacobian product through the KKT conditions."""
        if saved_state is None:
            raise RuntimeError("NativeQP: backward called on a forward run without grad")
        st, P, q, A, w, z, s = saved_state
        with torch.enable_grad():
            P_ = P.detach().requires_grad_(True) if P is not None else None
            q_ = q.detach().requires_grad_(True)
            A_ = A.detach().requires_grad_(True)
            H, g, h_all, x_p, q_n = self._reduce(st, P_, q_, A_)
            w_, z_ = ReducedKKT.apply(H, g, st.G, h_all[:, st.keep], w, z, s)
            primal, dual = self._recover(st, P_, q_n, x_p, w_, z_)
            inputs = [t for t in (P_, q_, A_) if t is not None]
            raw_grads = torch.autograd.grad((primal, dual), inputs, (dprimal, ddual), allow_unused=True)
        grads = [torch.zeros_like(t) if gr is None else gr for t, gr in zip(inputs, raw_grads)]
        if P is None:
            return None, grads[0], grads[1]
        return grads[0], grads[1], grads[2]
