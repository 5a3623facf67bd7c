"""Distances (19), the selection weights (20)-(22) relative to the nearest point, and their compiled kernels.

See :mod:`torch_mpcrl.idw` (Numerics) for why the expanded form, the cancellation zone and the
relative weights are computed as they are.
"""

from __future__ import annotations

import numba
import numpy as np
import torch
from torch import Tensor

__all__ = ["D2_FLOOR", "augment", "expanded_rows", "squared_distances", "relative_weights", "host_sums", "HOST_BLOCK"]

D2_FLOOR = 1e-30
"""Floor on the scaled squared distance d^2 (see the package docstring, Numerics)."""
HOST_BLOCK = 16
"""Query rows per block of :func:`host_sums`: two (16, M_max = 5000) float64 arrays fit a 2 MB L2 cache."""


def augment(b: Tensor) -> Tensor:
    """Columns ``[b_i; |b_i|^2; 1]``, shape (q + 2, M): ``[-2a, 1, |a|^2] @ aug(b) = d^2`` (19)."""
    return torch.cat([b, b.square().sum(-1, keepdim=True), torch.ones_like(b[:, :1])], -1).mT


def expanded_rows(a: Tensor, b_aug: Tensor) -> tuple[Tensor, Tensor]:
    """Rows ``[-2a, 1, |a|^2]`` (P, q + 2), whose product with ``b_aug`` is (19) in expanded form,
    and the bound (P, 1) of its cancellation zone: entries above it are accurate and > D2_FLOOR."""
    a_sq = a.square().sum(-1, keepdim=True)
    thr = (torch.finfo(a.dtype).eps ** 0.25 * (a_sq + b_aug[a.shape[-1]].max())).clamp_min(D2_FLOOR)
    return torch.cat([-2.0 * a, torch.ones_like(a_sq), a_sq], -1), thr


def squared_distances(a: Tensor, b_aug: Tensor, refine: bool = True) -> tuple[Tensor, Tensor]:
    """Pairwise scaled squared distances, eq. (19), ``d^2[p, i] = |a_p - b_i|^2``.

    Parameters
    ----------
    a : Tensor, shape (P, q)
        Scaled query points ``phi(eta)`` (may require grad).
    b_aug : Tensor, shape (q + 2, M), M >= 1
        ``augment(phi(eta_i))`` of the stored points.
    refine : bool, default True
        Recompute near-zero entries in difference form.  ``False`` (the sums of
        rule (27), which need absolute accuracy only) skips it and ``nearest``.

    Returns
    -------
    d2 : Tensor, shape (P, M)
        ``d^2 >= D2_FLOOR``, accurate (and with accurate gradient w.r.t. ``a``) also
        where ``a_p`` is (almost) equal to ``b_i``.
    nearest : Tensor, shape (P, 1)
        ``argmin_i d^2[p, i]`` (long).
    """
    q = a.shape[-1]
    a_rows, thr = expanded_rows(a, b_aug)
    d2 = a_rows @ b_aug
    if not refine:
        return d2.clamp_min_(0.0), torch.empty(0, dtype=torch.long, device=a.device)
    if bool((d2.detach().amin(-1, keepdim=True) <= thr).any()):
        # usually few stored points are near a query: the columns that can hold a pair in the zone
        # (a cheap superset), then the pairs among them, recomputed in difference form
        cols = (d2.detach().amin(0) <= thr.max()).nonzero().flatten()
        i, j = (d2.detach()[:, cols] <= thr).nonzero(as_tuple=True)
        b_near = b_aug[:q, cols].mT.contiguous()
        d2 = d2.index_put_((i, cols[j]), (a[i] - b_near[j]).square().sum(-1).clamp_min(D2_FLOOR))
    return d2, d2.detach().min(-1, keepdim=True)[1]


def relative_weights(a: Tensor, pts: Tensor, dim: int, weighting: str) -> tuple[Tensor, Tensor, Tensor]:
    """Weights (20)/(21) relative to the nearest point k: ``u_i = w_i / w_k = c r_i``.

    ``a`` (Q, q): the scaled queries (18) relative to the points' origin; ``pts``: the stored points'
    columns :func:`augment` (q + 2, M). Returns ``r`` (Q, M) with ``r_k = 0`` (``u_k = 1`` is handled analytically),
    ``c`` (Q, 1), which carries the gradient w.r.t. ``d_k^2``, and ``k`` (Q, 1).
    (20): ``r_i = 1 / d_i^2``, ``c = d_k^2``.  (21): with ``L = d^2 + log d^2``
    and the constant shift ``m = L_k``, ``r_i = exp(m - L_i)``, ``c = exp(L_k - m)``.
    """
    d2, k = squared_distances(a, pts)  # (19)
    d2_k = (a - pts[:dim, k[:, 0]].mT).square().sum(-1, keepdim=True).clamp_min(D2_FLOOR)
    with torch.no_grad():  # drop k from the sums: r_k = 0 (no gradient flows through
        d2.scatter_(-1, k, torch.inf)  # an inf entry: every path is multiplied by r_k or 1/inf)
    if weighting == "inverse":  # (20)
        return torch.reciprocal(d2), d2_k, k
    nlw, nlw_k = torch.log(d2).add_(d2), torch.log(d2_k) + d2_k  # -log w, (21)
    m = nlw_k.detach()
    # exp(m - nlw) in place (Q x M arrays: a new one per operation costs as much as the arithmetic)
    return nlw.neg_().add_(m).exp_(), torch.exp(nlw_k - m), k


def host_sums(a: Tensor, pts: Tensor, t_pow: Tensor, weighting: str) -> tuple[Tensor, Tensor]:
    """The sums ``[s_0, s_1, s_2]`` (Q, 3) of ``IDWVariance._sums`` and ``k`` (Q,), without autograd.

    ``a`` (Q, q): the scaled queries relative to the points' origin; ``pts`` (q + 2, M) and ``t_pow``
    (M, 3) the data set's columns and ``[1, t_i, t_i^2]``. The operations of :func:`relative_weights` on
    ``HOST_BLOCK`` query rows at a time, so that the (rows, M) arrays stay in the cache (a batch's statistics, 300
    queries x 5000 points, make 12 MB arrays; each pass over them costs as much as
    its arithmetic): the expanded form (19) by one GEMM, then :func:`_refine`
    (Numba) for the cancellation zone (recomputed in difference form), ``k`` and
    ``d_k^2`` (:func:`_nearest_terms`), then the weights in NumPy (its log and exp
    are vectorised) and the sums by one GEMM.  Equal to the autograd path to
    rounding (log and exp of another library: ~1e-14 relative in (24)).
    """
    n, q, P = pts.shape[1], pts.shape[0] - 2, a.shape[0]
    a_rows, thr = expanded_rows(a, pts)
    a_np, thr_np = a.numpy(), thr.numpy()[:, 0]
    b_np = np.ascontiguousarray(pts[:q].numpy().T)  # (M, q): a point per row for the difference form
    rows = max(min(HOST_BLOCK, P), 1)
    d2, u = torch.empty(rows, n, dtype=a.dtype), torch.empty(rows, n, dtype=a.dtype)
    d2_np, u_np = d2.numpy(), u.numpy()
    sums, k, d2_k = torch.empty(P, 3, dtype=a.dtype), np.empty(P, np.int64), np.empty(P, a_np.dtype)
    for p0 in range(0, P, rows):
        p1 = min(p0 + rows, P)
        D, U = d2_np[: p1 - p0], u_np[: p1 - p0]
        torch.mm(a_rows[p0:p1], pts, out=d2[: p1 - p0])  # (19), expanded form
        zone = np.flatnonzero(D <= thr_np[p0:p1, None])  # cancellation zone (few entries)
        _refine(D, zone, a_np[p0:p1], b_np)
        k[p0:p1] = D.argmin(1)
        _nearest_terms(D, a_np[p0:p1], b_np, k[p0:p1], d2_k[p0:p1])
        if weighting == "inverse":  # (20): r_i = 1 / d_i^2, c = d_k^2
            np.divide(1.0, D, out=U)
            torch.mm(u[: p1 - p0], t_pow, out=sums[p0:p1])
            sums[p0:p1] *= torch.from_numpy(d2_k[p0:p1, None])
        else:  # (21): r_i = exp(m - L_i), L = d^2 + log d^2, m = L_k; c = 1
            np.log(D, out=U)
            _shift(U, D, np.log(d2_k[p0:p1]) + d2_k[p0:p1])
            np.exp(U, out=U)
            torch.mm(u[: p1 - p0], t_pow, out=sums[p0:p1])
    return sums, torch.from_numpy(k)


@numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def _refine(d2, zone, a, b) -> None:  # pragma: no cover
    """The entries ``zone`` (flat indices) of d2 (R, M), (19) in expanded form, recomputed as
    ``|a_p - b_i|^2`` (a (R, q), b (M, q)) and floored at D2_FLOOR, as :func:`squared_distances` does
    in its cancellation zone."""
    M = d2.shape[1]
    for f in zone:
        p, i = f // M, f % M
        d2[p, i] = _difference_form(a, b, p, i)


@numba.njit(cache=True, nogil=True)
def _shift(u, d2, m) -> None:  # pragma: no cover
    """``u = m - (log d^2 + d^2)`` in place, u holding ``log d^2``: ``m - L`` of (21)."""
    for p in range(u.shape[0]):
        for i in range(u.shape[1]):
            u[p, i] = m[p] - (u[p, i] + d2[p, i])


@numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def _nearest_terms(d2, a, b, k, d2_k) -> None:  # pragma: no cover
    """``d2_k[p] = |a_p - b_k|^2`` (floored) of the nearest point ``k[p]``, and ``d2[p, k] = inf``:
    its term, ``u_k = 1``, is written out analytically (see :meth:`IDWVariance._sums`)."""
    for p in range(d2.shape[0]):
        d2_k[p] = _difference_form(a, b, p, k[p])
        d2[p, k[p]] = np.inf


@numba.njit(cache=True, nogil=True, inline="always")
def _difference_form(a, b, p, i):  # pragma: no cover
    """``max(|a_p - b_i|^2, D2_FLOOR)``, a query and a stored point per row of a and b (the callers
    let the sum be reordered, so that it vectorises: the order of torch's sum is not fixed either)."""
    s = 0.0
    for c in range(a.shape[1]):
        diff = a[p, c] - b[i, c]
        s += diff * diff
    return max(s, D2_FLOOR)
