"""What every QP solver of :mod:`torch_mpcrl.qp` shares: the failure type and the status codes.

The reduced QP of this package is always

    min_w 1/2 w'H w + g'w   s.t.   G w <= h   [and F w = f]

batched over a leading dimension B (H (B, d, d) positive semidefinite, G (k, d) shared
by the batch unless said otherwise).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["QPSolveError", "STATUS", "bmv", "null_space"]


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


_SOLVED, _MAX_ITER, _INFEASIBLE, _UNBOUNDED, _NON_FINITE = range(5)
STATUS = ("solved", "max_iter", "infeasible", "unbounded", "non_finite")
"""The status names, indexed by the codes that :func:`torch_mpcrl.qp.solve_reduced` returns."""


def bmv(M: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Batched matrix-vector product ``M v`` for M (..., r, c) and v (..., c), shape (..., r): the
    products of the reduced QPs' KKT residuals (and of the sparse path's reduction of (5))."""
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def null_space(A: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Orthonormal null-space basis and pseudo-inverse of a constant equality matrix, from one SVD.

    The equality elimination of every constant QP here: ``A x = b`` holds exactly for
    ``x = Y b + Z w`` (b in the range of A), with Z (n, n - rank) an orthonormal basis of
    null(A) and Y (n, m) the pseudo-inverse of A. Used by :class:`~torch_mpcrl.qp.NativeQP`
    (the zero cone of the cone program) and by the MPC's structured reduction of (5b)
    (:mod:`torch_mpcrl.mpc.structured`, also for u_0 = a of (7)). An orthonormal basis,
    not condensing in input coordinates: that is ill-conditioned for unstable models.

    Parameters
    ----------
    A : numpy.ndarray
        (m, n) with m >= 1.

    Returns
    -------
    Z : numpy.ndarray
        (n, n - rank).
    Y : numpy.ndarray
        (n, m), the pseudo-inverse on the numerical range (singular values above
        ``max(m, n) * eps * S[0]``).
    rank : int
        The numerical rank.
    """
    U, S, Vt = np.linalg.svd(A)
    rank = int((S > S[0] * max(A.shape) * np.finfo(float).eps).sum()) if S.size else 0
    Z = Vt[rank:].T
    Y = Vt[:rank].T @ np.diag(1.0 / S[:rank]) @ U[:, :rank].T
    return Z, Y, rank
