"""IDW interpolation and variance of the value function (paper Sec. IV, eqs. 18-24, 27).

Notation follows "Variance-driven exploration for learning-based MPC": a point is
``eta = (theta, s)`` in R^q (parameters first, then state), the data set D holds
points ``eta_i`` with value targets ``V_t,i`` (e.g. the p-step TD targets of eq. 26),
and ``V_hat(eta)`` is the (MPC) predictor whose IDW variance is ``r^2`` (eq. 24).
The gradient (28) is obtained by autograd through :meth:`IDWVariance.forward`.

Numerics
--------
* Distances (19) use the expanded form ``|a|^2 + |b|^2 - 2 a.b`` as one GEMM of
  augmented matrices, with both sides taken relative to the mean of the stored
  ``phi(eta_i)``.  Entries where that form loses relative precision,
  ``d^2 <= eps^(1/4) (|a|^2 + max_i |b_i|^2)`` (i.e. near stored points), are
  recomputed with the difference form ``|a - b|^2``, so ``d^2`` and its gradient
  stay accurate (relative error ~1e-11 instead of ~eps / d^2).
* ``d^2`` is floored at ``D2_FLOOR = 1e-30``.  At a stored point (``d^2 = 0``) this
  makes ``v`` one-hot to within ``1e-30 / d_j^2`` (the exact case of eq. 22); the
  floor only acts at scaled distances below 1e-15, where the true gradient of ``v``
  is itself O(1e-15), and it keeps every ``1 / d^2`` and ``log d^2`` finite.
* The selection (22) is normalised by the weight of the nearest point k:
  ``u_i = w_i / w_k = c r_i <= 1``, ``v = u / sum(u)``.  For (21) this is done in log
  space, ``u_i = exp(L_k - L_i)`` with ``L = -log w = d^2 + log d^2`` (a max-shifted
  ``softmax(log w)``), so nothing under- or overflows, even at ``d^2 ~ 1e4``.
* The k-th term is written out analytically with ``u_k = 1`` (a constant), and the
  other sums ``sum_{i != k} u_i [1, t_i, t_i^2]`` (``t = V_t - mean(V_t)``) come from
  one GEMM.  The gradient w.r.t. ``d_k^2`` is carried by the factor ``c`` of the
  small off-k sums, so autograd never forms the cancelling ``1 - v_k`` of a plain
  softmax, which makes the gradient noisy (error ~ eps / |phi(eta) - phi(eta_k)|)
  close to a stored point.  (24) is then
  ``r^2 = ((t_k - h)^2 + sum_{i != k} u_i (t_i - h)^2) / sum_i u_i``, ``h = V_hat -
  mean(V_t)``, the off-k part expanded in powers of ``t_i``.
* Without autograd on the CPU (a batch's variance statistics: 300 queries x 5000
  points) the same operations run on blocks of 16 query rows in NumPy and Numba
  (``_sums_host``), so the (rows, M) arrays stay in the cache; values equal the
  autograd path's to rounding (~1e-15 relative), 2-3x faster on a run's data.
"""

from __future__ import annotations

from typing import Any, Literal, Optional, Union

import numba
import numpy as np
import torch
from torch import Tensor

__all__ = ["IDWVariance", "D2_FLOOR", "HOST_PATH", "augment", "expanded_rows", "squared_distances", "sums_27", "rule_27"]

D2_FLOOR = 1e-30
"""Floor on the scaled squared distance d^2 (see module docstring, Numerics)."""

ArrayLike = Union[Tensor, np.ndarray, list, tuple, float]

HOST_PATH = True
"""Evaluate IDW statistics without autograd on the CPU through compiled kernels (``IDWVariance._sums_host``, equal
to the torch path to ~1e-15); set to False to use the torch path everywhere (the tests and benchmarks compare them)."""
_HOST_BLOCK = 16
"""Query rows per block of the host path: two (16, M_max = 5000) float64 arrays fit a 2 MB L2 cache."""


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


class IDWVariance(torch.nn.Module):
    """IDW interpolation (23) and IDW variance (24) over a bounded data set (27).

    Parameters
    ----------
    eta_min, eta_max : array_like, shape (q,)
        Bounds defining the scaling (18); ``eta = (theta, s)``, theta first.
    weighting : {"exp", "inverse"}, default "exp"
        ``"exp"``: ``w = exp(-d^2) / d^2`` (21); ``"inverse"``: ``w = 1 / d^2`` (20).
    max_samples : int, default 5000
        ``M_max`` of Sec. IV-C; once reached, new points go through rule (27).
    dtype : torch.dtype, default torch.float64
        A real floating-point dtype (others raise ``TypeError``).
    device : torch.device or str, optional

    Notes
    -----
    Buffers (all in ``state_dict``): ``eta_min``, ``eta_max``, ``eta_data``
    (M_max, q), ``v_data`` (M_max,), ``count`` (number of stored points) and
    ``sum_d2`` (M_max,), the summed squared distances ``S_i = sum_j d^2(eta_i, eta_j)``
    of rule (27).  Evaluating with an empty data set raises ``RuntimeError``.
    If several stored points coincide with a query, (22) is ambiguous; the weight
    is then split equally among them.
    Queries (``eta``, ``v_hat``) must be finite, like the data ``add`` accepts;
    NaN or inf raise ``ValueError``.
    """

    # buffers (registered in __init__; declared for type checkers)
    eta_min: Tensor
    eta_max: Tensor
    eta_data: Tensor
    v_data: Tensor
    count: Tensor
    sum_d2: Tensor
    _phi_aug: Tensor
    _t_pow: Tensor
    _t_mean: Tensor
    _centre: Tensor
    _gain: Tensor
    _origin: Tensor

    def __init__(
        self,
        eta_min: ArrayLike,
        eta_max: ArrayLike,
        weighting: Literal["exp", "inverse"] = "exp",
        max_samples: int = 5000,
        dtype: torch.dtype = torch.float64,
        device: Optional[Union[torch.device, str]] = None,
    ) -> None:
        super().__init__()
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TypeError(
                f"dtype must be a real floating-point torch.dtype. Expected: e.g. torch.float64. Got: {dtype!r}."
            )
        lo = torch.as_tensor(eta_min, dtype=dtype, device=device).detach().clone()
        hi = torch.as_tensor(eta_max, dtype=dtype, device=device).detach().clone()
        if lo.ndim != 1 or lo.shape != hi.shape or lo.numel() == 0:
            raise ValueError(
                "eta_min and eta_max must be non-empty 1-D with equal shapes. "
                f"Expected: (q,) and (q,). Got: {tuple(lo.shape)} and {tuple(hi.shape)}."
            )
        if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()):
            raise ValueError("eta_min and eta_max must be finite. Expected: finite values. Got: nan/inf.")
        if not (hi > lo).all():
            raise ValueError(
                "eta_max must exceed eta_min elementwise. Expected: eta_max > eta_min. "
                f"Got: eta_max - eta_min = {(hi - lo).tolist()}."
            )
        if weighting not in ("exp", "inverse"):
            raise ValueError(f"weighting is not a known choice. Expected: 'exp' or 'inverse'. Got: {weighting!r}.")
        if isinstance(max_samples, bool) or not isinstance(max_samples, (int, np.integer)) or max_samples < 1:
            raise ValueError(f"max_samples must be a positive int. Expected: int >= 1. Got: {max_samples!r}.")
        self.weighting = weighting
        self.max_samples = int(max_samples)
        q, m = lo.numel(), self.max_samples
        kw: dict[str, Any] = dict(dtype=dtype, device=lo.device)
        self.register_buffer("eta_min", lo)
        self.register_buffer("eta_max", hi)
        self.register_buffer("eta_data", torch.zeros(m, q, **kw))
        self.register_buffer("v_data", torch.zeros(m, **kw))
        self.register_buffer("count", torch.zeros((), dtype=torch.long, device=lo.device))
        self.register_buffer("sum_d2", torch.zeros(m, **kw))
        # derived caches (not in state_dict, rebuilt by load_state_dict): augment(phi(eta_i))
        # (q + 2, M_max, relative to _origin), [1, t, t^2] with t = V_t - mean(V_t), and (18)
        self.register_buffer("_phi_aug", torch.zeros(q + 2, m, **kw), persistent=False)
        self.register_buffer("_t_pow", torch.zeros(m, 3, **kw), persistent=False)
        self.register_buffer("_t_mean", torch.zeros((), **kw), persistent=False)
        self.register_buffer("_centre", torch.zeros(q, **kw), persistent=False)
        self.register_buffer("_gain", torch.zeros(q, **kw), persistent=False)
        self.register_buffer("_origin", torch.zeros(q, **kw), persistent=False)  # mean phi(eta_i)
        self.register_load_state_dict_post_hook(lambda mod, _keys: mod._refresh_cache())
        self._refresh_cache()

    # ------------------------------------------------------------------ data set
    @property
    def dim(self) -> int:
        """Dimension q of ``eta = (theta, s)``."""
        return self.eta_min.numel()

    @property
    def n_points(self) -> int:
        """Number M of points currently in the data set D."""
        return int(self.count)

    @property
    def points(self) -> Tensor:
        """Stored points ``eta_i``, a (n_points, q) view (treat as read-only)."""
        return self.eta_data[: self.n_points]

    @property
    def targets(self) -> Tensor:
        """Stored targets ``V_t,i``, a (n_points,) view (treat as read-only)."""
        return self.v_data[: self.n_points]

    def scale(self, eta: Tensor) -> Tensor:
        """Scaling (18): ``phi(eta) = diag(2 / (eta_max - eta_min)) (eta - (eta_max + eta_min) / 2)``."""
        return (eta - self._centre) * self._gain  # cached (eta_max + eta_min) / 2, 2 / (eta_max - eta_min)

    @torch.no_grad()
    def _refresh_cache(self) -> None:
        n = self.n_points
        self._centre, self._gain = 0.5 * (self.eta_max + self.eta_min), 2.0 / (self.eta_max - self.eta_min)
        phi = self.scale(self.eta_data[:n])
        self._origin = phi.mean(0) if n else torch.zeros_like(self._centre)
        self._phi_aug[:, :n] = augment(phi - self._origin)
        self._t_mean.fill_(self.v_data[:n].mean() if n else 0.0)
        t = self.v_data[:n] - self._t_mean
        self._t_pow[:n] = torch.stack([torch.ones_like(t), t, t * t], -1)

    def _as_tensor(self, x: ArrayLike) -> Tensor:
        """``x`` on the buffers' dtype/device, keeping any autograd graph."""
        kw: dict[str, Any] = dict(dtype=self.eta_data.dtype, device=self.eta_data.device)
        return x.to(**kw) if isinstance(x, Tensor) else torch.as_tensor(x, **kw)

    @torch.no_grad()
    def add(self, eta: ArrayLike, v_target: ArrayLike) -> tuple[int, int]:
        """Add samples ``(eta_i, V_t,i)`` to D, applying rule (27) once D is full.

        Below ``max_samples`` points are appended.  For a full set each new point
        is processed in order: with ``S_new = sum_i d^2(eta, eta_i)`` and
        ``S_i = sum_j d^2(eta_i, eta_j)``, it replaces ``argmin_i S_i`` if
        ``S_new > min_i S_i`` (27), otherwise it is dropped.  Both sums come from
        the closed form ``M |b|^2 - 2 b . sum_j b_j + sum_j |b_j|^2``, O(M q) per
        replacement.

        Parameters
        ----------
        eta : array_like, shape (K, q) or (q,)
        v_target : array_like, shape (K,) or scalar
            Value targets, e.g. the p-step TD predictions (26).

        Returns
        -------
        (n_added, n_replaced) : tuple of int
            Points appended, and points that replaced a stored one.
        """
        x = self._as_tensor(eta).detach()
        x = x[None] if x.ndim == 1 else x
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(
                f"eta has the wrong shape. Expected: (K, {self.dim}) or ({self.dim},). Got: {tuple(x.shape)}."
            )
        v = self._as_tensor(v_target).detach()
        if v.ndim > 1 or v.numel() != x.shape[0]:
            raise ValueError(f"v_target has the wrong shape. Expected: ({x.shape[0]},). Got: {tuple(v.shape)}.")
        v = v.reshape(-1)
        if not (torch.isfinite(x).all() and torch.isfinite(v).all()):
            raise ValueError("eta and v_target must be finite. Expected: finite values. Got: nan/inf.")
        phi, n = self.scale(x) - self._origin, self.n_points
        n_add = min(x.shape[0], self.max_samples - n)
        for c in range(0, n_add, 1024):  # append in chunks (memory: chunk x M)
            k = min(1024, n_add - c)
            new, new_aug = phi[c : c + k], augment(phi[c : c + k])
            d_new_old = squared_distances(new, self._phi_aug[:, :n], refine=False)[0] if n else new[:, :0]
            self.sum_d2[:n] += d_new_old.sum(0)
            self.sum_d2[n : n + k] = d_new_old.sum(1) + squared_distances(new, new_aug, refine=False)[0].sum(1)
            self.eta_data[n : n + k], self._phi_aug[:, n : n + k] = x[c : c + k], new_aug
            self.v_data[n : n + k] = v[c : c + k]
            n += k
        self.count.fill_(n)
        n_rep = 0
        if n_add < x.shape[0]:  # rule (27) for the remaining points, one at a time
            n_rep = self._replace(phi[n_add:], x[n_add:], v[n_add:])
        self._refresh_cache()  # O(M q): new _origin and target mean
        return n_add, n_rep

    @torch.no_grad()
    def _replace(self, new: Tensor, x: Tensor, v: Tensor) -> int:
        """Rule (27) for the points ``new`` (scaled, relative to ``_origin``) into a full set.

        With the stored points ``b_i`` (M of them), ``sigma = sum_i b_i`` and
        ``tau = sum_i |b_i|^2``, the sums of (27) are
        ``S_i = M |b_i|^2 - 2 b_i . sigma + tau`` and, for a candidate ``y``,
        ``S(y) = M |y|^2 - 2 y . sigma + tau``.  Each candidate in turn replaces
        ``argmin_i S_i`` if ``S(y) > min_i S_i``.  The loop is sequential, so it is
        compiled (:func:`rule_27`, Numba; after a replacement it evaluates only the
        slots that can hold the new minimum) and runs on the host (views of the
        buffers on CPU, a round trip from another device).
        """
        M = self.max_samples
        on_host = self._phi_aug.device.type == "cpu"
        pts = (self._phi_aug if on_host else self._phi_aug.cpu()).numpy()[:, :M]
        S = np.empty(M)
        slot_of = np.full(len(new), -1, dtype=np.int64)  # candidate -> the slot it took (-1: dropped)
        n_rep = rule_27(pts, np.ascontiguousarray(new.cpu().numpy()), S, slot_of)
        if not on_host:
            self._phi_aug[:, :M] = torch.from_numpy(pts).to(self._phi_aug.device)
        self.sum_d2.copy_(torch.from_numpy(S))
        if n_rep:  # a slot replaced twice holds its last candidate
            last = {int(s): r for r, s in enumerate(slot_of) if s >= 0}
            slots, rows = (torch.tensor(c, device=x.device) for c in zip(*last.items()))
            self.eta_data[slots], self.v_data[slots] = x[rows], v[rows]
        return n_rep

    # ------------------------------------------------------------------ IDW
    def _prepare(self, eta: ArrayLike) -> tuple[Tensor, bool]:
        if self.n_points == 0:
            raise RuntimeError("IDWVariance has no stored points; call add() before evaluating.")
        e = self._as_tensor(eta)
        single = e.ndim == 1
        e = e[None] if single else e
        if e.ndim != 2 or e.shape[1] != self.dim:
            raise ValueError(
                f"eta has the wrong shape. Expected: (Q, {self.dim}) or ({self.dim},). Got: {tuple(e.shape)}."
            )
        if not bool(torch.isfinite(e.detach()).all()):
            raise ValueError("eta must be finite. Expected: finite values. Got: nan/inf.")
        return e, single

    def _relative_weights(self, eta: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Weights (20)/(21) relative to the nearest point k: ``u_i = w_i / w_k = c r_i``.

        Returns ``r`` (Q, M) with ``r_k = 0`` (``u_k = 1`` is handled analytically),
        ``c`` (Q, 1), which carries the gradient w.r.t. ``d_k^2``, and ``k`` (Q, 1).
        (20): ``r_i = 1 / d_i^2``, ``c = d_k^2``.  (21): with ``L = d^2 + log d^2``
        and the constant shift ``m = L_k``, ``r_i = exp(m - L_i)``, ``c = exp(L_k - m)``.
        """
        a = self.scale(eta) - self._origin  # (18)
        pts = self._phi_aug[:, : self.n_points]
        d2, k = squared_distances(a, pts)  # (19)
        d2_k = (a - pts[: self.dim, k[:, 0]].mT).square().sum(-1, keepdim=True).clamp_min(D2_FLOOR)
        with torch.no_grad():  # drop k from the sums: r_k = 0 (no gradient flows through
            d2.scatter_(-1, k, torch.inf)  # an inf entry: every path is multiplied by r_k or 1/inf)
        if self.weighting == "inverse":  # (20)
            return torch.reciprocal(d2), d2_k, k
        nlw, nlw_k = torch.log(d2).add_(d2), torch.log(d2_k) + d2_k  # -log w, (21)
        m = nlw_k.detach()
        # exp(m - nlw) in place (Q x M arrays: a new one per operation costs as much as the arithmetic)
        return nlw.neg_().add_(m).exp_(), torch.exp(nlw_k - m), k

    def _sums(self, eta: Tensor, v_hat: Optional[Tensor] = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Sums for (22)-(24): ``s_j = sum_{i != k} u_i t_i^j`` (j = 0, 1, 2) and ``t_k``.

        ``t_i = V_t,i - mean(V_t)`` (centred for accuracy); the k-th term, ``u_k = 1``,
        is added analytically by the callers, so ``v_i = u_i / (1 + s_0)``.  Without
        autograd on the CPU (``eta`` and ``v_hat`` need no gradient, or grad mode is
        off) the sums come from :meth:`_sums_host`.
        """
        t_pow = self._t_pow[: self.n_points]  # [1, t_i, t_i^2]
        needs_grad = torch.is_grad_enabled() and (eta.requires_grad or (v_hat is not None and v_hat.requires_grad))
        if HOST_PATH and not needs_grad and eta.device.type == "cpu":
            sums, k = self._sums_host(eta.detach())
            s0, s1, s2 = sums.unbind(-1)
            return s0, s1, s2, t_pow[k, 1]
        r, c, k = self._relative_weights(eta)
        s0, s1, s2 = (c * (r @ t_pow)).unbind(-1)
        return s0, s1, s2, t_pow[k[:, 0], 1]

    def _sums_host(self, eta: Tensor) -> tuple[Tensor, Tensor]:
        """The sums ``[s_0, s_1, s_2]`` (Q, 3) of :meth:`_sums` and ``k`` (Q,), without autograd.

        The operations of :meth:`_relative_weights` on ``_HOST_BLOCK`` query rows at a
        time, so that the (rows, M) arrays stay in the cache (a batch's statistics, 300
        queries x 5000 points, make 12 MB arrays; each pass over them costs as much as
        its arithmetic): the expanded form (19) by one GEMM, then :func:`_refine`
        (Numba) for the cancellation zone (recomputed in difference form), ``k`` and
        ``d_k^2`` (:func:`_nearest_terms`), then the weights in NumPy (its log and exp
        are vectorised) and the sums by one GEMM.  Equal to the autograd path to
        rounding (log and exp of another library: ~1e-14 relative in (24)).
        """
        n, q, P = self.n_points, self.dim, eta.shape[0]
        a = self.scale(eta) - self._origin  # (18)
        pts, t_pow = self._phi_aug[:, :n], self._t_pow[:n]
        a_rows, thr = expanded_rows(a, pts)
        a_np, thr_np = a.numpy(), thr.numpy()[:, 0]
        b_np = np.ascontiguousarray(pts[:q].numpy().T)  # (M, q): a point per row for the difference form
        rows = max(min(_HOST_BLOCK, P), 1)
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
            if self.weighting == "inverse":  # (20): r_i = 1 / d_i^2, c = d_k^2
                np.divide(1.0, D, out=U)
                torch.mm(u[: p1 - p0], t_pow, out=sums[p0:p1])
                sums[p0:p1] *= torch.from_numpy(d2_k[p0:p1, None])
            else:  # (21): r_i = exp(m - L_i), L = d^2 + log d^2, m = L_k; c = 1
                np.log(D, out=U)
                _shift(U, D, np.log(d2_k[p0:p1]) + d2_k[p0:p1])
                np.exp(U, out=U)
                torch.mm(u[: p1 - p0], t_pow, out=sums[p0:p1])
        return sums, torch.from_numpy(k)

    def selection(self, eta: ArrayLike) -> Tensor:
        """Selection function ``v_i(eta)`` of eq. (22) with weights (20) or (21).

        Parameters
        ----------
        eta : array_like, shape (Q, q) or (q,)

        Returns
        -------
        Tensor, shape (Q, M) or (M,)
            Nonnegative, summing to one; one-hot at a stored point.
        """
        e, single = self._prepare(eta)
        r, c, k = self._relative_weights(e)
        u = (c * r).scatter(-1, k, 1.0)
        v = u / u.sum(-1, keepdim=True)
        return v[0] if single else v

    def interpolate(self, eta: ArrayLike) -> Tensor:
        """IDW interpolation (23): ``V_bar(eta) = sum_i v_i(eta) V_t,i``.

        Parameters
        ----------
        eta : array_like, shape (Q, q) or (q,)

        Returns
        -------
        Tensor, shape (Q,) or ()
        """
        e, single = self._prepare(eta)
        s0, s1, _, t_k = self._sums(e)
        v_bar = self._t_mean + (t_k + s1) / (1.0 + s0)  # (23)
        return v_bar[0] if single else v_bar

    def forward(self, eta: ArrayLike, v_hat: ArrayLike) -> Tensor:
        """IDW variance (24): ``r^2(eta) = sum_i v_i(eta) (V_t,i - V_hat(eta))^2``.

        Differentiable w.r.t. ``eta`` and ``v_hat``; backpropagating through it (and
        through ``v_hat`` into the MPC) gives the gradient (28).

        Parameters
        ----------
        eta : array_like, shape (Q, q) or (q,)
            Query points ``eta = (theta, s)``.
        v_hat : array_like, shape (Q,) or ()
            Predictor ``V_hat(eta)`` at the queries (may require grad).

        Returns
        -------
        Tensor, shape (Q,) or ()
        """
        e, single = self._prepare(eta)
        vh = self._as_tensor(v_hat)
        if vh.shape != e.shape[:1] and not (single and vh.ndim == 0):
            expected = "()" if single else f"({e.shape[0]},)"
            raise ValueError(f"v_hat has the wrong shape. Expected: {expected}. Got: {tuple(vh.shape)}.")
        if not bool(torch.isfinite(vh.detach()).all()):
            raise ValueError("v_hat must be finite. Expected: finite values. Got: nan/inf.")
        s0, s1, s2, t_k = self._sums(e, vh)
        h = vh.reshape(-1) - self._t_mean  # V_hat in the centred units of t
        # (24) = sum_i u_i (t_i - h)^2 / sum_i u_i, k-th term written out, the rest expanded
        r2 = ((t_k - h).square() + s2 - h * (2.0 * s1 - h * s0)) / (1.0 + s0)
        r2 = r2.clamp_min(0.0)  # guards rounding only
        return r2[0] if single else r2

    def extra_repr(self) -> str:
        """Summary shown by ``repr(module)``."""
        return f"dim={self.dim}, weighting={self.weighting!r}, max_samples={self.max_samples}, n_points={self.n_points}"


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


@numba.njit(cache=True, nogil=True)
def sums_27(pts: np.ndarray, sigma: np.ndarray, tau: float, S: np.ndarray) -> int:  # pragma: no cover
    """S_i = M |b_i|^2 - 2 b_i . sigma + tau into S (M,); returns the first argmin."""
    q, M = pts.shape[0] - 2, pts.shape[1]
    for i0 in range(0, M, 256):  # blocks of S stay in cache while the rows of pts pass
        i1 = min(i0 + 256, M)
        for i in range(i0, i1):
            S[i] = M * pts[q, i] + tau
        for c in range(q):
            w = 2.0 * sigma[c]
            for i in range(i0, i1):
                S[i] -= w * pts[c, i]
    k = 0
    for i in range(1, M):
        if S[i] < S[k]:
            k = i
    return k


@numba.njit(cache=True, nogil=True)
def _sum_27(rows: np.ndarray, M: int, sigma: np.ndarray, tau: float, i: int) -> float:  # pragma: no cover
    """One S_i from ``rows`` (M, q + 2) = pts', the operations of :func:`sums_27` in the same
    order (the same number)."""
    q = rows.shape[1] - 2
    s = M * rows[i, q] + tau
    for c in range(q):
        s -= (2.0 * sigma[c]) * rows[i, c]
    return s


@numba.njit(cache=True, nogil=True)
def rule_27(pts: np.ndarray, new: np.ndarray, S: np.ndarray, slot_of: np.ndarray) -> int:  # pragma: no cover
    """Rule (27), compiled: the candidates ``new`` (K, q) into the stored points ``pts``.

    ``pts`` (q + 2, M) holds the columns ``[b_i; |b_i|^2; 1]`` and is updated in place;
    on return ``S`` (M,) holds the sums ``S_i`` of the final set and ``slot_of[r]`` the
    slot candidate r replaced (it is left at -1 if dropped). Returns the replacements.

    ``S_i = M |b_i - c|^2 + tau - |sigma|^2 / M`` with the centroid ``c = sigma / M``:
    the minimum is the stored point nearest to the centroid, which a replacement moves
    by only ``|y - b_k| / M``. The slots are sorted by their sums at a reference
    centroid c0; after a replacement only those whose distance to c0 is within
    ``|c - c0|`` of an upper bound on the nearest distance (triangle inequality), and
    the replaced slots, can hold the minimum, and only they are evaluated (the
    reference moves when they become many). Every S_i compared is computed as in a
    full pass, so the choice is the full pass's.
    """
    q, M = pts.shape[0] - 2, pts.shape[1]
    sigma, tau = np.zeros(q), 0.0
    for i in range(M):  # in order (a reference can repeat it)
        for c in range(q):
            sigma[c] += pts[c, i]
        tau += pts[q, i]
    k = sums_27(pts, sigma, tau, S)
    S_k, n_rep = S[k], 0
    order = np.argsort(S, kind="mergesort")  # the reference: sums, centroid, replaced slots
    S0 = S.copy()
    sigma0, K0 = sigma.copy(), tau - (sigma @ sigma) / M
    margin = 1e-9 * (1.0 + max(abs(S0[order[0]]), abs(S0[order[-1]])))  # covers the rounding of the sums
    dirty = np.zeros(M, dtype=np.bool_)
    dirty_slots = np.empty(new.shape[0], dtype=np.int64)
    n_dirty = 0
    rows = np.ascontiguousarray(pts.T)  # a slot's numbers side by side for the few evaluated each time
    for r in range(new.shape[0]):
        y_sq, dot = 0.0, 0.0
        for c in range(q):
            y_sq += new[r, c] * new[r, c]
            dot += new[r, c] * sigma[c]
        if not M * y_sq - 2.0 * dot + tau > S_k:
            continue  # (27): y is not more remote than the most central stored point
        for c in range(q):
            sigma[c] += new[r, c] - pts[c, k]
            pts[c, k] = rows[k, c] = new[r, c]
        tau += y_sq - pts[q, k]
        pts[q, k], pts[q + 1, k] = rows[k, q], rows[k, q + 1] = y_sq, 1.0
        slot_of[r], n_rep = k, n_rep + 1
        if not dirty[k]:
            dirty[k] = True
            dirty_slots[n_dirty] = k
            n_dirty += 1
        # the next minimum: an upper bound U from the first unreplaced slot in the reference order,
        # then every slot that can reach it
        e2 = 0.0
        for c in range(q):
            e2 += (sigma[c] - sigma0[c]) ** 2
        e, K = np.sqrt(e2) / M, tau - (sigma @ sigma) / M
        t = 0
        while t < M and dirty[order[t]]:
            t += 1
        n = M
        if t < M:
            k, S_k = order[t], _sum_27(rows, M, sigma, tau, order[t])
            reach = e + np.sqrt(max(S_k + margin - K, 0.0) / M)
            limit = M * reach * reach + K0 + margin
            n = 0
            while n < M and S0[order[n]] <= limit:
                n += 1
        if 8 * n > M or 8 * n_dirty > M:  # the centroid moved far: a new reference (a full pass)
            k = sums_27(pts, sigma, tau, S)
            S_k = S[k]
            order = np.argsort(S, kind="mergesort")
            S0[:] = S
            sigma0[:], K0 = sigma, tau - (sigma @ sigma) / M
            dirty[:] = False
            n_dirty = 0
            continue
        for t in range(n):
            i = order[t]
            if not dirty[i]:
                s = _sum_27(rows, M, sigma, tau, i)
                if s < S_k or (s == S_k and i < k):
                    k, S_k = i, s
        for t in range(n_dirty):
            i = dirty_slots[t]
            s = _sum_27(rows, M, sigma, tau, i)
            if s < S_k or (s == S_k and i < k):
                k, S_k = i, s
    sums_27(pts, sigma, tau, S)
    return n_rep
