"""A batched interior point for the stage-wise QP (5) (:class:`~torch_mpcrl.qp.OCPQP`): :func:`solve_ocp`.

Mehrotra's predictor-corrector primal-dual interior point, from Mehrotra's starting point or from
a nearby solution (a warm start). Each Newton step eliminates the slacks sigma (a diagonal, per
constraint) and the inequality multipliers, and solves the remaining equality-constrained QP in
(dx, du) by the Riccati recursion of :mod:`torch_mpcrl.qp.riccati`; the predictor and the corrector
share one factorisation. The slacks and multipliers of the six inequality families are packed side by
side, (B, K) tensors (:func:`_pack`), so that the elementwise work of an iteration is a few operations
on them; on the CPU in float64 the residuals, the Newton step's elimination and recovery of slacks and
multipliers and the ratio test run as compiled kernels instead (:mod:`torch_mpcrl.qp._ocp_interior_host`,
with the Riccati kernels of :mod:`torch_mpcrl.qp._riccati_host`), the torch code the path on any other
device and dtype. :mod:`torch_mpcrl.qp.ocp_kkt` then solves the solved rows exactly on their
active set (:func:`~torch_mpcrl.qp.polish`) and differentiates the optimum
(:class:`~torch_mpcrl.qp.OCPSensitivity`).
"""

from __future__ import annotations

from typing import Any

import torch

from torch_mpcrl.qp import _ocp_interior_host
from torch_mpcrl.qp.riccati import OCPQP, OCPSolution, RiccatiFactors, _mv, _np, _on_host, riccati_factor, riccati_solve

__all__ = ["solve_ocp", "solve_ocp_with_retries"]


def _max_step(v: torch.Tensor, dv: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Largest alpha in (0, 1] per row with v + alpha dv >= 0 on the masked entries; v, dv (B, ...)."""
    ratio = torch.where((dv < 0) & mask, -v / dv.clamp(max=-1e-300), torch.ones_like(v))
    return -_rowmax(-ratio.reshape(v.shape[0], -1).clamp(max=1.0), -1.0)


#: go on with the unconverged rows alone once half of a batch has converged (:func:`solve_ocp`); False keeps
#: every row to the end (the tests compare the two)
_COMPACT = True

#: the compiled host kernels (:mod:`torch_mpcrl.qp._ocp_interior_host`) for CPU float64 data (with
#: riccati._HOST); False forces the torch path (the tests compare the two)
_HOST = True


def _step(
    T: torch.Tensor, L: torch.Tensor, dT: torch.Tensor, dL: torch.Tensor, M: torch.Tensor, on2: torch.Tensor,
    with_mu: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None]:  # fmt: skip
    """The largest step alpha in (0, 1] per row that keeps the packed slacks T and multipliers L (:func:`_pack`)
    nonnegative where M > 0 (``on2`` = [M > 0, M > 0]), and where ``with_mu`` the mean complementarity there."""
    if _HOST and _on_host(T, L, dT, dL, M):
        alpha, mu = T.new_empty(T.shape[0]), T.new_empty(T.shape[0] if with_mu else 0)
        _ocp_interior_host.kernels()[0](*(t.numpy() for t in (T, L, dT, dL, M, alpha, mu)), with_mu)
        return alpha, (mu if with_mu else None)
    alpha = _max_step(torch.cat([T, L], 1), torch.cat([dT, dL], 1), on2)
    a = alpha[:, None]
    return alpha, (_mu(T + a * dT, L + a * dL, M) if with_mu else None)


def _update(
    olds: tuple[torch.Tensor, ...], steps: tuple[torch.Tensor, ...], alpha: torch.Tensor, done: torch.Tensor
) -> tuple[torch.Tensor, ...]:
    """old + alpha step per row of each pair, the rows that are ``done`` kept (also where their step is
    not finite); in place by the host kernel where the iterates are its own contiguous CPU float64 tensors."""
    if _HOST and alpha.shape[0] and _on_host(alpha, *olds, *steps) and all(t.is_contiguous() for t in olds):
        update, Bsz = _ocp_interior_host.kernels()[4], alpha.shape[0]
        for old, dk in zip(olds, steps, strict=True):
            update(old.view(Bsz, -1).numpy(), dk.reshape(Bsz, -1).numpy(), alpha.numpy(), done.numpy())
        return olds
    if bool(done.any()):
        return tuple(torch.where(_b(done, d), o, o + _b(alpha, d) * d) for o, d in zip(olds, steps, strict=True))
    return tuple(o + _b(alpha, d) * d for o, d in zip(olds, steps, strict=True))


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


def _stage_blocks(qp: OCPQP) -> dict[str, Any]:
    """The stage matrices of (5a)-(5b) side by side, formed once per solve: H_k = [[Q, S'], [S, R]],
    [A_k, B_k], [q; r], and the transposes the products need, contiguous (so that :func:`_residuals`
    forms its eight stage products as three, each of N matmuls where the matrices are shared)."""
    b = max(t.shape[0] for t in (qp.Q, qp.S, qp.R))
    Q, S, R = (t.expand(b, *t.shape[1:]) for t in (qp.Q, qp.S, qp.R))
    H = torch.cat([torch.cat([Q, S.mT], -1), torch.cat([S, R], -1)], -2)
    bd = max(qp.A.shape[0], qp.B.shape[0])
    AB = torch.cat([qp.A.expand(bd, *qp.A.shape[1:]), qp.B.expand(bd, *qp.B.shape[1:])], -1)
    bq = max(qp.q.shape[0], qp.r.shape[0])
    h = torch.cat([qp.q.expand(bq, *qp.q.shape[1:]), qp.r.expand(bq, *qp.r.shape[1:])], -1)
    # _mv(M, v) multiplies by M[0].mT where M is shared: M = X.mT of a contiguous X is the fast case
    return {"H": H.mT.contiguous().mT, "AB": AB.mT.contiguous().mT, "ABt": AB.contiguous().mT, "h": h}


def _residuals(qp: OCPQP, v: dict[str, torch.Tensor], blocks: dict[str, Any]) -> dict[str, torch.Tensor]:
    """Gradients of the objective, model and inequality residuals of the current iterate
    (``blocks`` of :func:`_stage_blocks`)."""
    x, u, pi = v["x"], v["u"], v["pi"]
    n = x.shape[-1]
    xk = x[:, :-1]
    z = torch.cat([xk, u], -1)
    g = _mv(blocks["H"], z) + blocks["h"]
    gx, gu = g[..., :n], g[..., n:]
    gN = _mv(qp.QN, x[:, -1]) + qp.qN
    abp = _mv(blocks["ABt"], pi)  # [A'pi; B'pi]
    if _HOST and _on_host(x, u, pi, g, gN, abp, qp.c, qp.C, qp.D, qp.C_N, qp.e, qp.e_N, qp.psi, qp.psi_N):
        return _residuals_host(qp, v, _host_data(qp, v, blocks), g, gN, _mv(blocks["AB"], z), abp)
    dyn = _mv(blocks["AB"], z) + qp.c - x[:, 1:]
    out = {"gx": gx, "gu": gu, "gN": gN, "dyn": dyn}
    out["p_hi"] = u - v["hi"] + v["t_hi"]
    out["p_lo"] = v["lo"] - u + v["t_lo"]
    out["p1"] = _cx(qp.C, xk) + _cx(qp.D, u) - v["sig"] + v["t1"] - qp.e
    out["pN"] = _cx(qp.C_N, x[:, -1]) - v["sigN"] + v["tN"] - qp.e_N
    # dual residuals (x_0 is fixed, so its row is left out; fixed inputs too)
    rx = gx + abp[..., :n] + _ct(qp.C, v["lam1"])
    rx = torch.cat([rx[:, 1:] - pi[:, :-1], (gN - pi[:, -1] + _ct(qp.C_N, v["lamN"]))[:, None]], 1)
    ru = v["free"] * (gu + abp[..., n:] + _ct(qp.D, v["lam1"]) + v["z_hi"] - v["z_lo"])
    rs = qp.psi - v["lam1"] - v["lam2"]
    rsN = qp.psi_N - v["lamN"] - v["lam2N"]
    out["dual"] = torch.cat([t.reshape(t.shape[0], -1) for t in (rx, ru, rs, rsN)], 1)
    return out


def _host_data(qp: OCPQP, v: dict[str, torch.Tensor], blocks: dict[str, Any]) -> dict[str, Any]:
    """NumPy views of the data the host kernels read in every iteration, formed once per solve (kept in
    ``blocks``): the soft constraints' C (b, N, n_c, n), D, C_N (b, n_cN, n), e, e_N, psi, psi_N, the
    model's c, the bounds and masks of :func:`_start`, and the packed masks M."""
    if "host" not in blocks:
        N = qp.R.shape[1]
        C = qp.C if qp.C.dim() == 4 else qp.C.expand(1, N, *qp.C.shape)
        D = qp.D if qp.D.dim() == 4 else qp.D.expand(1, N, *qp.D.shape)
        CN = qp.C_N if qp.C_N.dim() == 3 else qp.C_N[None]
        keys = ("C", "D", "CN", "e", "eN", "psi", "psiN", "c", "lo", "hi", "free", "M")
        ts = (C, D, CN, qp.e, qp.e_N, qp.psi, qp.psi_N, qp.c, v["lo"], v["hi"], v["free"], v["_M"])
        blocks["host"] = dict(zip(keys, map(_np, ts), strict=True))
    return blocks["host"]


def _residuals_host(
    qp: OCPQP, v: dict[str, torch.Tensor], h: dict[str, Any], g: torch.Tensor, gN: torch.Tensor, ABz: torch.Tensor,
    abp: torch.Tensor,
) -> dict[str, torch.Tensor]:  # fmt: skip
    """:func:`_residuals` after its stage products in one host kernel, with the convergence test's terms
    per row (``"stats"``, :mod:`torch_mpcrl.qp._ocp_interior_host`) in place of the dual residuals;
    ``h`` of :func:`_host_data`."""
    x, u = v["x"], v["u"]
    Bsz, n = x.shape[0], x.shape[-1]
    out = {"gx": g[..., :n], "gu": g[..., n:], "gN": gN, "dyn": torch.empty_like(v["pi"])}
    out["p_hi"], out["p_lo"] = torch.empty_like(u), torch.empty_like(u)
    out["p1"], out["pN"] = torch.empty_like(v["t1"]), torch.empty_like(v["tN"])
    out["stats"] = x.new_empty(Bsz, 4)
    data = [t.numpy() for t in (x, u, v["pi"], out["gx"], out["gu"], gN, ABz)]
    data += [h["c"], abp.numpy(), v["_T"].numpy(), v["_L"].numpy(), h["M"], h["lo"], h["hi"], h["free"]]
    data += [h[k] for k in ("C", "D", "CN", "e", "eN", "psi", "psiN")]
    res = (out["dyn"], out["p_hi"], out["p_lo"], out["p1"], out["pN"], out["stats"])
    _ocp_interior_host.kernels()[3](*data, *(t.numpy() for t in res))
    return out


def _pairs(v: dict[str, torch.Tensor]) -> list[tuple[str, str, str]]:
    """(slack, multiplier, mask) of each inequality family."""
    return [("t_hi", "z_hi", "m_hi"), ("t_lo", "z_lo", "m_lo"), ("t1", "lam1", "m1"), ("sig", "lam2", "m1"),
            ("tN", "lamN", "mN"), ("sigN", "lam2N", "mN")]  # fmt: skip


def _spans(v: dict[str, torch.Tensor]) -> list[tuple[str, str, str, tuple[int, ...], int, int]]:
    """(slack, multiplier, mask, shape, first, last column) of each family in the packed (B, K) layout
    of :func:`_pack`: the families side by side, in the order of :func:`_pairs`."""
    out, first = [], 0
    for t, lam, mask in _pairs(v):
        shape = tuple(v[t].shape)
        last = first + v[t][0].numel()
        out.append((t, lam, mask, shape, first, last))
        first = last
    return out


def _pack(v: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The slacks, multipliers and masks of all families as (B, K) tensors (the families side by side),
    so that the interior point's elementwise work is a few operations on them, not a few per family."""
    ts, lams, masks = _families(v)
    return _flat(v, ts), _flat(v, lams), _flat(v, masks)


def _unpack(v: dict[str, torch.Tensor], spans: list[Any], T: torch.Tensor, L: torch.Tensor) -> None:
    """v's slacks and multipliers as views of the packed T and L (:func:`_pack`), kept as "_T", "_L" too."""
    v["_T"], v["_L"] = T, L
    for t, lam, _, shape, first, last in spans:
        v[t], v[lam] = T[:, first:last].reshape(shape), L[:, first:last].reshape(shape)


def _views(spans: list[Any], X: torch.Tensor, which: int) -> dict[str, torch.Tensor]:
    """A packed (B, K) tensor per family: keyed by slack (which = 0) or multiplier (which = 1)."""
    return {sp[which]: X[:, sp[4] : sp[5]].reshape(sp[3]) for sp in spans}


def _newton(
    qp: OCPQP, v: dict[str, torch.Tensor], res: dict[str, torch.Tensor], rc: torch.Tensor, factors: Any,
    W: torch.Tensor, packed: tuple[torch.Tensor, torch.Tensor, torch.Tensor], spans: list[Any], blocks: dict[str, Any],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
    """One Newton direction of the interior point for complementarity residuals ``rc`` (packed, per
    multiplier; W the packed barrier weights lam / t): (dx, du, dpi, dT, dL), dT and dL packed
    (``blocks`` of :func:`_stage_blocks`)."""
    T, L, M = packed
    Bsz = T.shape[0]
    data = (T, L, M, W, rc, res["p_hi"], res["p_lo"], res["p1"], res["pN"], res["gx"], res["gu"], res["gN"])
    if _HOST and _on_host(*data, v["free"], qp.C, qp.D, qp.C_N, qp.psi, qp.psi_N):
        return _newton_host(qp, v, res, factors, data, _host_data(qp, v, blocks))
    # r_p of each family (that of sigma >= 0 is zero: its slack is sigma)
    zero1, zeroN = res["p1"].new_zeros(Bsz, res["p1"][0].numel()), res["pN"].new_zeros(Bsz, res["pN"][0].numel())
    RP = torch.cat([res["p_hi"].reshape(Bsz, -1), res["p_lo"].reshape(Bsz, -1), res["p1"].reshape(Bsz, -1), zero1,
                    res["pN"].reshape(Bsz, -1), zeroN], 1)  # fmt: skip
    VV = M * (L * RP - rc) / T  # v = (lam r_p - r_c) / t for each family
    w, lv = _views(spans, W, 1), _views(spans, L + VV, 1)
    d1, dN = w["lam1"] + w["lam2"], w["lamN"] + w["lam2N"]
    gs = qp.psi - lv["lam1"] - lv["lam2"]
    gsN = qp.psi_N - lv["lamN"] - lv["lam2N"]
    coef = v["m1"] * (lv["lam1"] + w["lam1"] * gs / d1)
    coefN = v["mN"] * (lv["lamN"] + w["lamN"] * gsN / dN)
    qt = res["gx"] + _ct(qp.C, coef)
    rt = res["gu"] + _ct(qp.D, coef) + lv["z_hi"] - lv["z_lo"]
    qNt = res["gN"] + _ct(qp.C_N, coefN)
    dx, du, pi_new = riccati_solve(factors, qp.A, qp.B, qt, rt * v["free"], qNt, res["dyn"], v["free"])
    a1 = _cx(qp.C, dx[:, :-1]) + _cx(qp.D, du)
    aN = _cx(qp.C_N, dx[:, -1])
    dsig = v["m1"] * (w["lam1"] * a1 - gs) / d1
    dsigN = v["mN"] * (w["lamN"] * aN - gsN) / dN
    # the step of each family's constraint value: t + G >= 0 is the linearised constraint
    G = torch.cat([t.reshape(Bsz, -1) for t in (du, -du, a1 - dsig, -dsig, aN - dsigN, -dsigN)], 1)
    dT = M * (-RP - G)
    dL = M * (VV + W * G)
    return dx, du, pi_new - v["pi"], dT, dL


def _newton_host(
    qp: OCPQP, v: dict[str, torch.Tensor], res: dict[str, torch.Tensor], factors: Any, data: tuple[torch.Tensor, ...],
    h: dict[str, Any],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
    """:func:`_newton` with its elementwise work before and after the Riccati solve in two host kernels
    (:mod:`torch_mpcrl.qp._ocp_interior_host`); ``h`` of :func:`_host_data`."""
    T, L, M, W = data[:4]
    N, n, n_c = qp.R.shape[1], qp.Q.shape[-1], qp.e.shape[-1]
    VV, gs, gsN = torch.empty_like(T), T.new_empty(T.shape[0], N, n_c), T.new_empty(T.shape[0], qp.e_N.shape[-1])
    qt, rt, qNt = T.new_empty(T.shape[0], N, n), torch.empty_like(v["u"]), T.new_empty(T.shape[0], n)
    _, pre, post, _, _ = _ocp_interior_host.kernels()
    soft = [h[k] for k in ("C", "D", "CN")]
    pre(
        *(t.numpy() for t in data),
        h["free"],
        *soft,
        h["psi"],
        h["psiN"],
        *(t.numpy() for t in (VV, qt, rt, qNt, gs, gsN)),
    )
    dx, du, pi_new = riccati_solve(factors, qp.A, qp.B, qt, rt, qNt, res["dyn"], v["free"])
    dT, dL = torch.empty_like(T), torch.empty_like(T)
    post(*(t.numpy() for t in (M, W, VV, *data[5:9], gs, gsN, dx, du)), *soft, dT.numpy(), dL.numpy())
    return dx, du, pi_new - v["pi"], dT, dL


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


def _mu(T: torch.Tensor, L: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
    """Mean complementarity t'lam per row of packed slacks T and multipliers L (:func:`_pack`), masks M."""
    return (M * T * L).sum(1) / M.sum(1).clamp(min=1.0)


def _conv_terms(
    v: dict[str, torch.Tensor], res: dict[str, torch.Tensor]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per row: the largest masked primal residual, the largest dual residual, and the largest terms
    they are measured against (|x|, |u|, |sigma|; |gx|, |gu|, |gN|, |pi|)."""
    if "stats" in res:
        return res["stats"].unbind(1)  # type: ignore[return-value]
    Bsz = v["x"].shape[0]
    prim = torch.cat([(res[k] * w).reshape(Bsz, -1) for k, w in (("dyn", 1.0), ("p_hi", v["m_hi"]),
                      ("p_lo", v["m_lo"]), ("p1", v["m1"]), ("pN", v["mN"]))], 1)  # fmt: skip
    flat = lambda *ts: torch.cat([t.reshape(Bsz, -1).abs() for t in ts], 1)  # noqa: E731
    return (_rowmax(prim.abs()), _rowmax(res["dual"].abs()), _rowmax(flat(v["x"], v["u"], v["sig"], v["sigN"])),
            _rowmax(flat(res["gx"], res["gu"], res["gN"], v["pi"])))  # fmt: skip


@torch.no_grad()
def solve_ocp(
    qp: OCPQP, tol: float = 1e-10, max_iter: int = 60, centring: float = 0.0, start: OCPSolution | None = None,
    _resume: tuple[int, torch.Tensor] | None = None,
) -> OCPSolution:  # fmt: skip
    """Solve the stage-wise QP (5) of every row by a Mehrotra predictor-corrector interior point.

    Status per row: ``"solved"`` (the residuals of (5b)-(5d), of stationarity and the mean
    complementarity all <= ``tol`` relative to the size of their terms), ``"max_iter"``, ``"infeasible"`` (a fixed or
    boxed input with u_lo > u_hi: the only way this QP can be infeasible, since the soft
    constraints (5c) always hold with a large enough sigma) or ``"non_finite"``. Rows that
    have converged keep their iterate; the others go on, by themselves once half the rows of a batch
    of 8 or more have converged (the batch compacted, as often as that happens). ``centring`` > 0 makes every step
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
    blocks = _stage_blocks(qp)
    if _resume is not None:
        assert start is not None  # the iterate it goes on from
        _resume_from(v, start)
    elif start is None:
        _mehrotra_start(qp, v, blocks)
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
    mu_last = torch.full_like(scale_p, torch.inf)[:, None].repeat(1, 3) if _resume is None else _resume[1]
    spans = _spans(v)
    T, L, M = _pack(v)
    _unpack(v, spans, T, L)
    v["_M"] = M
    on = M > 0
    on2 = torch.cat([on, on], 1)
    it = 0 if _resume is None else _resume[0]
    compact = False
    while True:
        res = _residuals(qp, v, blocks)
        mu = _mu(T, L, M)
        prim, dual, sp, sd = _conv_terms(v, res)
        # relative to the size of the terms in each residual (states far from the origin and
        # unstable models make them large, and the round-off floor with them)
        sp, sd = torch.maximum(scale_p, 1.0 + sp), torch.maximum(scale_d, 1.0 + sd)
        conv = (prim <= tol * sp) & (dual <= tol * sd) & (mu <= tol * sp)
        bad |= ~(torch.isfinite(prim) & torch.isfinite(dual) & torch.isfinite(mu))
        done |= conv | bad
        if bool(done.all()) or it == max_iter:
            break
        if _COMPACT and Bsz >= 8 and 2 * int(done.sum()) >= Bsz:  # half the rows done: go on with the others
            compact = True
            break
        it += 1
        W = M * L / T
        factors = _factor(qp, v, _views(spans, W, 1))
        # predictor (affine scaling), then Mehrotra's corrector on the same factors
        TL = T * L
        _, _, _, dT, dL = _newton(qp, v, res, TL, factors, W, (T, L, M), spans, blocks)
        _, mu_aff = _step(T, L, dT, dL, M, on2, with_mu=True)
        assert mu_aff is not None
        sigma = (mu_aff / mu.clamp(min=1e-300)).clamp(max=1.0) ** 3
        # safeguard: a row whose mean complementarity did not halve in its last three steps after 15
        # (Mehrotra's heuristic can cycle) takes a centred step without the second-order term
        slow = ((mu > 0.5 * mu_last[:, 0]) & (it > 15)) | (centring > 0)
        sigma = torch.where(slow, sigma.clamp(min=centring if centring > 0 else 0.3), sigma)
        so = (~slow).to(mu.dtype)
        rc = TL + so[:, None] * dT * dL - (sigma * mu)[:, None]
        dx, du, dpi, dT, dL = _newton(qp, v, res, rc, factors, W, (T, L, M), spans, blocks)
        alpha = 0.995 * _step(T, L, dT, dL, M, on2)[0]
        mu_last = torch.where(done[:, None], mu_last, torch.cat([mu_last[:, 1:], mu[:, None]], 1))
        alpha = torch.where(done, 0.0, alpha)
        # rows that are done keep their iterate (also where their step is not finite)
        v["x"], v["u"], v["pi"], T, L = _update((v["x"], v["u"], v["pi"], T, L), (dx, du, dpi, dT, dL), alpha, done)
        _unpack(v, spans, T, L)
    status = [
        "infeasible" if bool(i) else "non_finite" if bool(b) else "solved" if bool(c) else "max_iter"
        for i, b, c in zip(infeasible.tolist(), bad.tolist(), conv.tolist(), strict=True)
    ]
    z = {k: v[k] * v[m] for k, m in (("z_hi", "m_hi"), ("z_lo", "m_lo"))}
    c = {k: v[k].contiguous() for k in ("sig", "sigN", "lam1", "lam2", "lamN", "lam2N", "t_hi", "t_lo", "t1", "tN")}
    sol = OCPSolution(
        v["x"], v["u"], c["sig"], c["sigN"], v["pi"], z["z_hi"], z["z_lo"], c["lam1"], c["lam2"], c["lamN"],
        c["lam2N"], c["t_hi"], c["t_lo"], c["t1"], c["tN"], status, it,
    )  # fmt: skip
    if compact:
        idx = torch.nonzero(~done).flatten()
        rest = solve_ocp(qp.rows(idx), tol, max_iter, centring, sol.rows(idx), _resume=(it, mu_last[idx]))
        sol = sol.with_rows(idx, rest)._replace(iterations=rest.iterations)
    return sol


def solve_ocp_with_retries(
    qp: OCPQP, tol: float = 1e-10, max_iter: int = 60, start: OCPSolution | None = None
) -> tuple[OCPSolution, int]:
    """:func:`solve_ocp` (from ``start`` where given), and the rows that run out of iterations once more,
    cold with ``4 * max_iter`` iterations: first with Mehrotra's corrector, then centred (``centring=0.1``)
    for the rows still left. Returns the solution and how many retries ran (0-2).

    Unstable models with inputs on their bounds need many iterations: a Frey et al. draw with
    |eig A| up to 1.54 needed up to 214 in some rows (the centred retry alone did not converge in 240),
    an SQP step QP of the cart pendulum with learned physics (|eig A| 2.0, N = 30, all 30 inputs on a
    bound) 113; the centred retry is for rows on which Mehrotra's heuristic stalls."""
    sol = solve_ocp(qp, tol, max_iter, start=start)
    retries = 0
    for centring in (0.0, 0.1):
        again = [i for i, s in enumerate(sol.status) if s == "max_iter"]
        if not again:
            break
        retries += 1
        idx = torch.as_tensor(again, device=qp.x0.device)
        sol = sol.with_rows(idx, solve_ocp(qp.rows(idx), tol, 4 * max_iter, centring=centring))
    return sol, retries


def _resume_from(v: dict[str, torch.Tensor], it: OCPSolution) -> None:
    """The interior point's own iterate ``it`` (of the rows it goes on with, :func:`solve_ocp`) as its start."""
    pairs = (("x", "x"), ("u", "u"), ("pi", "pi"), ("t_hi", "t_hi"), ("t_lo", "t_lo"), ("z_hi", "z_hi"),
             ("z_lo", "z_lo"), ("sig", "sigma"), ("sigN", "sigma_N"), ("t1", "t"), ("tN", "t_N"), ("lam1", "lam"),
             ("lam2", "lam_s"), ("lamN", "lam_N"), ("lam2N", "lam_sN"))  # fmt: skip
    for key, field in pairs:
        v[key] = getattr(it, field).clone()


def _factor(qp: OCPQP, v: dict[str, torch.Tensor], W: dict[str, torch.Tensor]) -> RiccatiFactors:
    """The Riccati factors of the Newton system, ``W`` the barrier weights lam / t of each family."""
    Bsz = v["x"].shape[0]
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
    return riccati_factor(qp.A, qp.B, Qt, St, Rt, QNt, v["free"])


def _mehrotra_start(qp: OCPQP, v: dict[str, torch.Tensor], blocks: dict[str, Any]) -> None:
    """Mehrotra's starting point (as in OOQP): the full affine Newton step from ``_start``'s point
    for the primal variables (it satisfies the model (5b)), slacks and multipliers shifted per row
    to be positive and then balanced (each by half their complementarity over the other's sum)."""
    spans = _spans(v)
    T, L, M = _pack(v)
    _unpack(v, spans, T, L)
    v["_M"] = M
    W = M * L / T
    factors = _factor(qp, v, _views(spans, W, 1))
    res = _residuals(qp, v, blocks)
    dx, du, dpi, dT, dL = _newton(qp, v, res, T * L, factors, W, (T, L, M), spans, blocks)
    v["x"], v["u"], v["pi"] = v["x"] + dx, v["u"] + du, v["pi"] + dpi
    on = M > 0
    if not bool(on.any()):  # no inequality: that step solved the QP
        return
    Tn, Ln = T + dT, L + dL
    shift_t = 1.5 * _rowmax(torch.where(on, -Tn, 0.0)) + 1e-2
    shift_l = 1.5 * _rowmax(torch.where(on, -Ln, 0.0)) + 1e-2
    Tn, Ln = Tn + shift_t[:, None], Ln + shift_l[:, None]
    tl, st, sl = (M * Tn * Ln).sum(1), (M * Tn).sum(1), (M * Ln).sum(1)
    dt, dl = 0.5 * tl / sl.clamp(min=1e-300), 0.5 * tl / st.clamp(min=1e-300)
    _unpack(v, spans, torch.where(on, Tn + dt[:, None], T), torch.where(on, Ln + dl[:, None], L))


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
