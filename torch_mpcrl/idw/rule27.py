"""Rule (27): which stored point a new one replaces once the data set is full, compiled (Numba)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba
import numpy as np
import torch
from torch import Tensor

if TYPE_CHECKING:  # annotations only
    from torch_mpcrl.idw.variance import IDWVariance

__all__ = ["replace_27", "sums_27", "rule_27"]


def replace_27(ds: IDWVariance, new: Tensor, x: Tensor, v: Tensor) -> int:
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
    M = ds.max_samples
    on_host = ds._phi_aug.device.type == "cpu"
    pts = (ds._phi_aug if on_host else ds._phi_aug.cpu()).numpy()[:, :M]
    S = np.empty(M)
    slot_of = np.full(len(new), -1, dtype=np.int64)  # candidate -> the slot it took (-1: dropped)
    n_rep = rule_27(pts, np.ascontiguousarray(new.cpu().numpy()), S, slot_of)
    if not on_host:
        ds._phi_aug[:, :M] = torch.from_numpy(pts).to(ds._phi_aug.device)
    ds.sum_d2.copy_(torch.from_numpy(S))
    if n_rep:  # a slot replaced twice holds its last candidate
        last = {int(s): r for r, s in enumerate(slot_of) if s >= 0}
        slots, rows = (torch.tensor(c, device=x.device) for c in zip(*last.items()))
        ds.eta_data[slots], ds.v_data[slots] = x[rows], v[rows]
    return n_rep


# ------------------------------------------------------------------ IDW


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
