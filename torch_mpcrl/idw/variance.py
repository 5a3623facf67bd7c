"""The IDW variance module (eqs. 18-24) and its data set under rule (27); gradient (28) by autograd."""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from torch_mpcrl.idw.distances import augment, host_sums, relative_weights, squared_distances
from torch_mpcrl.idw.rule27 import replace_27

__all__ = ["IDWVariance"]

ArrayLike = Tensor | np.ndarray | list | tuple | float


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

    host_path: bool = True
    """Evaluate without autograd on the CPU through compiled kernels (:func:`~torch_mpcrl.idw.distances.host_sums`,
    equal to the torch path to ~1e-15); set it to False (on the class or an instance) to use the torch path
    everywhere (the tests and ``benchmarks/idw.py`` compare the two)."""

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
        device: torch.device | str | None = None,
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
            n_rep = replace_27(self, phi[n_add:], x[n_add:], v[n_add:])
        self._refresh_cache()  # O(M q): new _origin and target mean
        return n_add, n_rep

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

    def _sums(self, eta: Tensor, v_hat: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Sums for (22)-(24): ``s_j = sum_{i != k} u_i t_i^j`` (j = 0, 1, 2) and ``t_k``.

        ``t_i = V_t,i - mean(V_t)`` (centred for accuracy); the k-th term, ``u_k = 1``,
        is added analytically by the callers, so ``v_i = u_i / (1 + s_0)``.  Without
        autograd on the CPU (``eta`` and ``v_hat`` need no gradient, or grad mode is
        off) the sums come from :func:`~torch_mpcrl.idw.distances.host_sums`.
        """
        t_pow = self._t_pow[: self.n_points]  # [1, t_i, t_i^2]
        needs_grad = torch.is_grad_enabled() and (eta.requires_grad or (v_hat is not None and v_hat.requires_grad))
        if self.host_path and not needs_grad and eta.device.type == "cpu":
            sums, k = host_sums(
                self.scale(eta.detach()) - self._origin, self._phi_aug[:, : self.n_points], t_pow, self.weighting
            )
            s0, s1, s2 = sums.unbind(-1)
            return s0, s1, s2, t_pow[k, 1]
        r, c, k = relative_weights(
            self.scale(eta) - self._origin, self._phi_aug[:, : self.n_points], self.dim, self.weighting
        )
        s0, s1, s2 = (c * (r @ t_pow)).unbind(-1)
        return s0, s1, s2, t_pow[k[:, 0], 1]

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
        r, c, k = relative_weights(
            self.scale(e) - self._origin, self._phi_aug[:, : self.n_points], self.dim, self.weighting
        )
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
