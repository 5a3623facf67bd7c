"""A batched interior point for the stage-wise QP (5) (:class:`~torch_mpcrl.qp.OCPQP`): :func:`solve_ocp`.

Mehrotra's predictor-corrector primal-dual interior point, from Mehrotra's starting point or from
a nearby solution (a warm start). Each Newton step eliminates the slacks sigma (a diagonal, per
constraint) and the inequality multipliers, and solves the remaining equality-constrained QP in
(dx, du) by the Riccati recursion of :mod:`torch_mpcrl.qp.riccati`; the predictor and the corrector
share one factorisation. :mod:`torch_mpcrl.qp.ocp_kkt` then solves the solved rows exactly on their
active set (:func:`~torch_mpcrl.qp.polish`) and differentiates the optimum
(:class:`~torch_mpcrl.qp.OCPSensitivity`).
"""

from __future__ import annotations

from typing import Any

import torch

from torch_mpcrl.qp.riccati import OCPQP, OCPSolution, RiccatiFactors, _mv, riccati_factor, riccati_solve

__all__ = ["solve_ocp"]


def _max_step(v: torch.Tensor, dv: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Largest alpha in (0, 1] per row with v + alpha dv >= 0 on the masked entries; v, dv (B, ...)."""
    ratio = torch.where((dv < 0) & mask, -v / dv.clamp(max=-1e-300), torch.ones_like(v))
    return -_rowmax(-ratio.reshape(v.shape[0], -1).clamp(max=1.0), -1.0)


def _rowmax(t: torch.Tensor, floor: float = 0.0) -> torch.Tensor:
    """max over dim 1 of a (B, k) tensor, ``floor`` where k = 0 or below it."""
    return torch.cat([t, t.new_full((t.shape[0], 1), floor)], 1).amax(1)


def _cx(C: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """C x of (5c) per row (and stage): C constant (r, c), or per row and stage (b, N, r, c) with x (B, N, c),
    or per row (b, r, c) with x (B, c); b = 1 (shared) or B."""
    return x @ C.mT if C.dim() == 2 else (C @ x.unsqueeze(-1)).squeeze(-1)


def _ct(C: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
    """C' lam of (5c) per row (and stage), C as in :func:`_cx`, lam (B, N, r) or (B, r)."""
    return lam @ C if C.dim() == 2 else (C.mT @ lam.unsqueeze(-1)).squeeze(-1)


def _residuals(qp: OCPQP, v: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Gradients of the objective, model and inequality residuals of the current iterate."""
    x, u, pi = v["x"], v["u"], v["pi"]
    xk = x[:, :-1]
    gx = _mv(qp.Q, xk) + _mv(qp.S.mT, u) + qp.q
    gu = _mv(qp.S, xk) + _mv(qp.R, u) + qp.r
    gN = _mv(qp.QN, x[:, -1]) + qp.qN
    dyn = _mv(qp.A, xk) + _mv(qp.B, u) + qp.c - x[:, 1:]
    out = {"gx": gx, "gu": gu, "gN": gN, "dyn": dyn}
    out["p_hi"] = u - v["hi"] + v["t_hi"]
    out["p_lo"] = v["lo"] - u + v["t_lo"]
    out["p1"] = _cx(qp.C, xk) + _cx(qp.D, u) - v["sig"] + v["t1"] - qp.e
    out["pN"] = _cx(qp.C_N, x[:, -1]) - v["sigN"] + v["tN"] - qp.e_N
    # dual residuals (x_0 is fixed, so its row is left out; fixed inputs too)
    rx = gx + _mv(qp.A.mT, pi) + _ct(qp.C, v["lam1"])
    rx = torch.cat([rx[:, 1:] - pi[:, :-1], (gN - pi[:, -1] + _ct(qp.C_N, v["lamN"]))[:, None]], 1)
    ru = v["free"] * (gu + _mv(qp.B.mT, pi) + _ct(qp.D, v["lam1"]) + v["z_hi"] - v["z_lo"])
    rs = qp.psi - v["lam1"] - v["lam2"]
    rsN = qp.psi_N - v["lamN"] - v["lam2N"]
    out["dual"] = torch.cat([t.reshape(t.shape[0], -1) for t in (rx, ru, rs, rsN)], 1)
    return out


def _pairs(v: dict[str, torch.Tensor]) -> list[tuple[str, str, str]]:
    """(slack, multiplier, mask) of each inequality family."""
    return [("t_hi", "z_hi", "m_hi"), ("t_lo", "z_lo", "m_lo"), ("t1", "lam1", "m1"), ("sig", "lam2", "m1"),
            ("tN", "lamN", "mN"), ("sigN", "lam2N", "mN")]  # fmt: skip


def _newton(
    qp: OCPQP, v: dict[str, torch.Tensor], res: dict[str, torch.Tensor], rc: dict[str, torch.Tensor],
    factors: Any, W: dict[str, torch.Tensor],
) -> dict[str, torch.Tensor]:  # fmt: skip
    """One Newton direction of the interior point for complementarity residuals ``rc`` (per multiplier)."""
    # v = (lam r_p - r_c) / t for each family (r_p of sigma >= 0 is zero: its slack is sigma)
    pr = {"z_hi": res["p_hi"], "z_lo": res["p_lo"], "lam1": res["p1"], "lamN": res["pN"]}
    vv = {}
    for t, lam, mask in _pairs(v):
        rp = pr.get(lam, torch.zeros_like(v[t]))
        vv[lam] = v[mask] * (v[lam] * rp - rc[lam]) / v[t]
    d1, dN = W["lam1"] + W["lam2"], W["lamN"] + W["lam2N"]
    gs = qp.psi - (v["lam1"] + vv["lam1"]) - (v["lam2"] + vv["lam2"])
    gsN = qp.psi_N - (v["lamN"] + vv["lamN"]) - (v["lam2N"] + vv["lam2N"])
    coef = v["m1"] * ((v["lam1"] + vv["lam1"]) + W["lam1"] * gs / d1)
    coefN = v["mN"] * ((v["lamN"] + vv["lamN"]) + W["lamN"] * gsN / dN)
    qt = res["gx"] + _ct(qp.C, coef)
    rt = res["gu"] + _ct(qp.D, coef) + (v["z_hi"] + vv["z_hi"]) - (v["z_lo"] + vv["z_lo"])
    qNt = res["gN"] + _ct(qp.C_N, coefN)
    dx, du, pi_new = riccati_solve(factors, qp.A, qp.B, qt, rt * v["free"], qNt, res["dyn"], v["free"])
    a1 = _cx(qp.C, dx[:, :-1]) + _cx(qp.D, du)
    aN = _cx(qp.C_N, dx[:, -1])
    dsig = v["m1"] * (W["lam1"] * a1 - gs) / d1
    dsigN = v["mN"] * (W["lamN"] * aN - gsN) / dN
    d = {"x": dx, "u": du, "pi": pi_new - v["pi"], "sig": dsig, "sigN": dsigN}
    d["t_hi"] = v["m_hi"] * (-res["p_hi"] - du)
    d["z_hi"] = v["m_hi"] * (vv["z_hi"] + W["z_hi"] * du)
    d["t_lo"] = v["m_lo"] * (-res["p_lo"] + du)
    d["z_lo"] = v["m_lo"] * (vv["z_lo"] - W["z_lo"] * du)
    d["t1"] = v["m1"] * (-res["p1"] - (a1 - dsig))
    d["lam1"] = v["m1"] * (vv["lam1"] + W["lam1"] * (a1 - dsig))
    d["lam2"] = v["m1"] * (vv["lam2"] - W["lam2"] * dsig)
    d["tN"] = v["mN"] * (-res["pN"] - (aN - dsigN))
    d["lamN"] = v["mN"] * (vv["lamN"] + W["lamN"] * (aN - dsigN))
    d["lam2N"] = v["mN"] * (vv["lam2N"] - W["lam2N"] * dsigN)
    return d


def _start(qp: OCPQP) -> dict[str, torch.Tensor]:
    """A strictly interior start: inputs inside their box, x_0 = s and the other states 0 (an
    unstable model rolled out over the horizon would start from huge states), slacks >= 1."""
    Bsz, (N, m), n_c, n_cN = qp.x0.shape[0], qp.R.shape[-3:-1], qp.e.shape[-1], qp.e_N.shape[-1]
    like = qp.x0
    shape_u = (Bsz, N, m)
    lo, hi = qp.u_lo.expand(shape_u), qp.u_hi.expand(shape_u)
    fin_lo, fin_hi = torch.isfinite(lo), torch.isfinite(hi)
    free = lo < hi
    v: dict[str, torch.Tensor] = {"free": free.to(like.dtype)}
    v["m_hi"] = (fin_hi & free).to(like.dtype)
    v["m_lo"] = (fin_lo & free).to(like.dtype)
    v["lo"], v["hi"] = torch.where(fin_lo, lo, 0.0), torch.where(fin_hi, hi, 0.0)
    width = torch.where(fin_lo & fin_hi, hi - lo, torch.ones_like(lo))
    delta = (0.25 * width).clamp(max=1.0)
    u = torch.minimum(
        torch.maximum(torch.zeros_like(lo), v["lo"] + delta), torch.where(fin_hi, v["hi"] - delta, torch.inf)
    )
    u = torch.where(fin_lo | fin_hi, u, 0.0)
    u = torch.where(free, u, torch.where(fin_lo, lo, 0.0))
    x = torch.cat([qp.x0[:, None], qp.x0.new_zeros(Bsz, N, qp.x0.shape[1])], 1)
    v.update(x=x, u=u, pi=like.new_zeros(Bsz, N, like.shape[1]))
    one = torch.ones_like(u)
    v["t_hi"] = torch.where(v["m_hi"] > 0, (v["hi"] - u).clamp(min=1e-8), one)
    v["t_lo"] = torch.where(v["m_lo"] > 0, (u - v["lo"]).clamp(min=1e-8), one)
    v["z_hi"], v["z_lo"] = v["m_hi"].clone(), v["m_lo"].clone()
    viol = _cx(qp.C, x[:, :-1]) + _cx(qp.D, u) - qp.e
    violN = _cx(qp.C_N, x[:, -1]) - qp.e_N
    v["m1"] = like.new_ones(Bsz, N, n_c)
    v["mN"] = like.new_ones(Bsz, n_cN)
    v["sig"] = viol.clamp(min=0.0) + 1.0
    v["t1"] = v["sig"] - viol
    v["sigN"] = violN.clamp(min=0.0) + 1.0
    v["tN"] = v["sigN"] - violN
    half, halfN = (0.5 * qp.psi).clamp(min=1e-2), (0.5 * qp.psi_N).clamp(min=1e-2)
    v["lam1"], v["lam2"] = half.expand(Bsz, N, n_c).clone(), half.expand(Bsz, N, n_c).clone()
    v["lamN"], v["lam2N"] = halfN.expand(Bsz, n_cN).clone(), halfN.expand(Bsz, n_cN).clone()
    return v


def _flat(v: dict[str, torch.Tensor], keys: list[str]) -> torch.Tensor:
    """The tensors ``keys`` of v (B, ...) side by side, (B, total)."""
    Bsz = v["x"].shape[0]
    return torch.cat([v[k].reshape(Bsz, -1) for k in keys], 1)


def _families(v: dict[str, torch.Tensor]) -> tuple[list[str], list[str], list[str]]:
    """(slacks, multipliers, masks) of the inequality families (:func:`_pairs`), in one order."""
    pairs = _pairs(v)
    return [p[0] for p in pairs], [p[1] for p in pairs], [p[2] for p in pairs]


def _mu(v: dict[str, torch.Tensor], extra: dict[str, torch.Tensor] | None = None, alpha: Any = None) -> torch.Tensor:
    """Mean complementarity t'lam per row (of the point v + alpha * extra when given)."""
    ts, lams, masks = _families(v)
    tt, ll, mask = _flat(v, ts), _flat(v, lams), _flat(v, masks)
    if extra is not None:
        a = alpha[:, None]
        tt, ll = tt + a * _flat(extra, ts), ll + a * _flat(extra, lams)
    return (mask * tt * ll).sum(1) / mask.sum(1).clamp(min=1.0)


@torch.no_grad()
def solve_ocp(
    qp: OCPQP, tol: float = 1e-10, max_iter: int = 60, centring: float = 0.0, start: OCPSolution | None = None
) -> OCPSolution:
    """Solve the stage-wise QP (5) of every row by a Mehrotra predictor-corrector interior point.

    Status per row: ``"solved"`` (the residuals of (5b)-(5d), of stationarity and the mean
    complementarity all <= ``tol`` relative to the size of their terms), ``"max_iter"``, ``"infeasible"`` (a fixed or
    boxed input with u_lo > u_hi: the only way this QP can be infeasible, since the soft
    constraints (5c) always hold with a large enough sigma) or ``"non_finite"``. Rows that
    have converged keep their iterate; the others go on. ``centring`` > 0 makes every step
    a centred one (sigma >= ``centring``, no second-order correction): slower, the retry for
    rows on which Mehrotra's heuristic stalls. :func:`torch_mpcrl.qp.polish` then solves the
    solved rows exactly on their active set.

    ``start`` (a solution of a nearby QP of the same shapes, e.g. the last call's shifted by one
    stage, or an SQP iterate's multipliers) replaces Mehrotra's starting point: its states, inputs and
    multipliers, moved into the interior (inputs at least 1e-2 inside their box where it is that wide,
    slacks and multipliers at least 1e-2; the IPM starts infeasible, as from any point).

    Examples
    --------
    >>> import torch
    >>> one = lambda *shape: torch.ones(*shape, dtype=torch.float64)
    >>> N = 3  # x+ = x + u, cost x^2 + u^2, |u| <= 0.5, x_0 = 2: the bound binds at k = 0
    >>> qp = OCPQP(A=one(1, N, 1, 1), B=one(1, N, 1, 1), c=0 * one(1, N, 1), Q=2 * one(1, N, 1, 1),
    ...            S=0 * one(1, N, 1, 1), R=2 * one(1, N, 1, 1), q=0 * one(1, N, 1), r=0 * one(1, N, 1),
    ...            QN=2 * one(1, 1, 1), qN=0 * one(1, 1), x0=2 * one(1, 1), u_lo=-0.5 * one(1, N, 1),
    ...            u_hi=0.5 * one(1, N, 1), C=one(0, 1), D=one(0, 1), e=one(1, N, 0), psi=one(0),
    ...            C_N=one(0, 1), e_N=one(1, 0), psi_N=one(0))
    >>> sol = solve_ocp(qp)
    >>> sol.status, round(float(sol.u[0, 0, 0]), 6)
    (['solved'], -0.5)
    """
    v = _start(qp)
    if start is None:
        _mehrotra_start(qp, v)
    else:
        _warm_start(qp, v, start)
    Bsz = v["x"].shape[0]
    infeasible = (qp.u_lo > qp.u_hi).expand_as(v["u"]).reshape(Bsz, -1).any(1)
    scale_p = 1.0 + torch.cat([t.expand(Bsz, *t.shape[1:]).reshape(Bsz, -1).abs() for t in
                               (qp.x0, qp.c, qp.e, qp.e_N, v["lo"], v["hi"])], 1).amax(1)  # fmt: skip
    psis = (qp.psi.expand(Bsz, -1), qp.psi_N.expand(Bsz, -1))
    scale_d = 1.0 + torch.cat([t.expand(Bsz, *t.shape[1:]).reshape(Bsz, -1).abs() for t in
                               (qp.q, qp.r, qp.qN, *psis)], 1).amax(1)  # fmt: skip
    done = infeasible.clone()
    bad = torch.zeros_like(done)
    mu_last = torch.full_like(scale_p, torch.inf)[:, None].repeat(1, 3)  # the last three
    it = 0
    while True:
        res = _residuals(qp, v)
        mu = _mu(v)
        prim = torch.cat([(res[k] * w).reshape(Bsz, -1) for k, w in (("dyn", 1.0), ("p_hi", v["m_hi"]),
                          ("p_lo", v["m_lo"]), ("p1", v["m1"]), ("pN", v["mN"]))], 1)  # fmt: skip
        prim = _rowmax(prim.abs())
        dual = _rowmax(res["dual"].abs())
        # relative to the size of the terms in each residual (states far from the origin and
        # unstable models make them large, and the round-off floor with them)
        flat = lambda *ts: torch.cat([t.reshape(Bsz, -1).abs() for t in ts], 1)  # noqa: E731
        sp = torch.maximum(scale_p, 1.0 + _rowmax(flat(v["x"], v["u"], v["sig"], v["sigN"])))
        sd = torch.maximum(scale_d, 1.0 + _rowmax(flat(res["gx"], res["gu"], res["gN"], v["pi"])))
        conv = (prim <= tol * sp) & (dual <= tol * sd) & (mu <= tol * sp)
        bad |= ~(torch.isfinite(prim) & torch.isfinite(dual) & torch.isfinite(mu))
        done |= conv | bad
        if bool(done.all()) or it == max_iter:
            break
        it += 1
        W, factors = _factor(qp, v)
        # predictor (affine scaling), then Mehrotra's corrector on the same factors
        rc = {lam: v[t] * v[lam] for t, lam, _ in _pairs(v)}
        d_aff = _newton(qp, v, res, rc, factors, W)
        a_aff = _step(v, d_aff)
        mu_aff = _mu(v, d_aff, a_aff)
        sigma = (mu_aff / mu.clamp(min=1e-300)).clamp(max=1.0) ** 3
        # safeguard: a row whose mean complementarity did not halve in its last three steps after 15
        # (Mehrotra's heuristic can cycle) takes a centred step without the second-order term
        slow = ((mu > 0.5 * mu_last[:, 0]) & (it > 15)) | (centring > 0)
        sigma = torch.where(slow, sigma.clamp(min=centring if centring > 0 else 0.3), sigma)
        so = (~slow).to(mu.dtype)
        rc = {lam: v[t] * v[lam] + _b(so, d_aff[t]) * d_aff[t] * d_aff[lam] - _b(sigma * mu, v[t])
              for t, lam, _ in _pairs(v)}  # fmt: skip
        d = _newton(qp, v, res, rc, factors, W)
        alpha = 0.995 * _step(v, d)
        mu_last = torch.where(done[:, None], mu_last, torch.cat([mu_last[:, 1:], mu[:, None]], 1))
        alpha = torch.where(done, 0.0, alpha)
        for key, dk in d.items():
            v[key] = v[key] + alpha.reshape(-1, *([1] * (dk.dim() - 1))) * dk
    status = [
        "infeasible" if bool(i) else "non_finite" if bool(b) else "solved" if bool(c) else "max_iter"
        for i, b, c in zip(infeasible.tolist(), bad.tolist(), conv.tolist(), strict=True)
    ]
    z = {k: v[k] * v[m] for k, m in (("z_hi", "m_hi"), ("z_lo", "m_lo"))}
    sol = OCPSolution(
        v["x"], v["u"], v["sig"], v["sigN"], v["pi"], z["z_hi"], z["z_lo"], v["lam1"], v["lam2"], v["lamN"],
        v["lam2N"], v["t_hi"], v["t_lo"], v["t1"], v["tN"], status, it,
    )  # fmt: skip
    return sol


def _factor(qp: OCPQP, v: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], RiccatiFactors]:
    """The barrier weights lam / t of each family and the Riccati factors of the Newton system."""
    Bsz = v["x"].shape[0]
    W = {lam: v[mask] * v[lam] / v[t] for t, lam, mask in _pairs(v)}
    Weff = v["m1"] * W["lam1"] * W["lam2"] / (W["lam1"] + W["lam2"])
    WeffN = v["mN"] * W["lamN"] * W["lam2N"] / (W["lamN"] + W["lam2N"])
    Qt, St, Rt, QNt = qp.Q, qp.S, qp.R + torch.diag_embed(W["z_hi"] + W["z_lo"]), qp.QN
    if qp.C.shape[-2]:  # without soft constraints their terms are zero
        Qt = Qt + (qp.C.mT * Weff[..., None, :]) @ qp.C
        St = St + (qp.D.mT * Weff[..., None, :]) @ qp.C
        Rt = Rt + (qp.D.mT * Weff[..., None, :]) @ qp.D
    if qp.C_N.shape[-2]:
        QNt = QNt + (qp.C_N.mT * WeffN[..., None, :]) @ qp.C_N
    Qt, St, QNt = (t.expand(Bsz, *t.shape[1:]) for t in (Qt, St, QNt))
    return W, riccati_factor(qp.A, qp.B, Qt, St, Rt, QNt, v["free"])


def _mehrotra_start(qp: OCPQP, v: dict[str, torch.Tensor]) -> None:
    """Mehrotra's starting point (as in OOQP): the full affine Newton step from ``_start``'s point
    for the primal variables (it satisfies the model (5b)), slacks and multipliers shifted per row
    to be positive and then balanced (each by half their complementarity over the other's sum)."""
    W, factors = _factor(qp, v)
    res = _residuals(qp, v)
    d = _newton(qp, v, res, {lam: v[t] * v[lam] for t, lam, _ in _pairs(v)}, factors, W)
    for key in ("x", "u", "pi"):
        v[key] = v[key] + d[key]
    pairs = _pairs(v)
    if not any(bool(v[mask].any()) for _, _, mask in pairs):  # no inequality: that step solved the QP
        return
    new = {k: v[k] + d[k] for t, lam, _ in pairs for k in (t, lam)}
    Bsz = v["x"].shape[0]
    low_t, low_l = v["x"].new_zeros(Bsz), v["x"].new_zeros(Bsz)
    for t, lam, mask in pairs:
        m = v[mask] > 0
        low_t = torch.maximum(low_t, _rowmax(torch.where(m, -new[t], 0.0).reshape(Bsz, -1)))
        low_l = torch.maximum(low_l, _rowmax(torch.where(m, -new[lam], 0.0).reshape(Bsz, -1)))
    shift_t, shift_l = 1.5 * low_t + 1e-2, 1.5 * low_l + 1e-2
    tl, st, sl = v["x"].new_zeros(Bsz), v["x"].new_zeros(Bsz), v["x"].new_zeros(Bsz)
    for t, lam, mask in pairs:
        m = v[mask]
        tt, ll = new[t] + _b(shift_t, new[t]), new[lam] + _b(shift_l, new[lam])
        new[t], new[lam] = tt, ll
        tl = tl + (m * tt * ll).reshape(Bsz, -1).sum(1)
        st = st + (m * tt).reshape(Bsz, -1).sum(1)
        sl = sl + (m * ll).reshape(Bsz, -1).sum(1)
    dt, dl = 0.5 * tl / sl.clamp(min=1e-300), 0.5 * tl / st.clamp(min=1e-300)
    for t, lam, mask in pairs:
        m = v[mask] > 0
        v[t] = torch.where(m, new[t] + _b(dt, new[t]), v[t])
        v[lam] = torch.where(m, new[lam] + _b(dl, new[lam]), v[lam])


def _warm_start(qp: OCPQP, v: dict[str, torch.Tensor], start: OCPSolution, floor: float = 1e-2) -> None:
    """``start``'s primal and dual point moved into the interior (:func:`solve_ocp`): x_0 = s, free inputs
    ``floor`` inside their box (or its middle, if narrower), slacks recomputed from the primal point and
    at least ``floor``, multipliers at least ``floor``."""
    x = torch.cat([qp.x0[:, None], start.x[:, 1:]], 1)
    lo, hi, free = v["lo"], v["hi"], v["free"] > 0
    width = torch.where((v["m_lo"] > 0) & (v["m_hi"] > 0), hi - lo, torch.inf)
    gap = torch.minimum(torch.full_like(width, floor), 0.5 * width)
    u = torch.where(v["m_lo"] > 0, torch.maximum(start.u, lo + gap), start.u)
    u = torch.where(v["m_hi"] > 0, torch.minimum(u, hi - gap), u)
    v.update(x=x, u=torch.where(free, u, v["u"]), pi=start.pi.clone())
    v["t_hi"] = torch.where(v["m_hi"] > 0, (hi - v["u"]).clamp(min=floor), v["t_hi"])
    v["t_lo"] = torch.where(v["m_lo"] > 0, (v["u"] - lo).clamp(min=floor), v["t_lo"])
    v["z_hi"] = v["m_hi"] * start.z_hi.clamp(min=floor)
    v["z_lo"] = v["m_lo"] * start.z_lo.clamp(min=floor)
    viol = _cx(qp.C, x[:, :-1]) + _cx(qp.D, v["u"]) - qp.e
    violN = _cx(qp.C_N, x[:, -1]) - qp.e_N
    v["sig"] = torch.maximum(start.sigma, viol).clamp(min=0.0) + floor
    v["t1"] = v["sig"] - viol
    v["sigN"] = torch.maximum(start.sigma_N, violN).clamp(min=0.0) + floor
    v["tN"] = v["sigN"] - violN
    v["lam1"], v["lam2"] = start.lam.clamp(min=floor), start.lam_s.clamp(min=floor)
    v["lamN"], v["lam2N"] = start.lam_N.clamp(min=floor), start.lam_sN.clamp(min=floor)


def _b(row: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """A per-row (B,) tensor shaped to broadcast against ``like`` (B, ...)."""
    return row.reshape(-1, *([1] * (like.dim() - 1)))


def _step(v: dict[str, torch.Tensor], d: dict[str, torch.Tensor]) -> torch.Tensor:
    """The largest step in (0, 1] that keeps every slack and multiplier nonnegative, per row."""
    ts, lams, masks = _families(v)
    mask = _flat(v, masks) > 0
    return _max_step(_flat(v, ts + lams), _flat(d, ts + lams), torch.cat([mask, mask], 1))
