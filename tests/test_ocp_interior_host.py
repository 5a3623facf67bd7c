"""The interior point's host kernels (torch_mpcrl.qp._ocp_interior_host) against its torch path.

References: the ratio test and mean complementarity of ocp_interior (``_max_step``, ``_mu``) on packed
random data (masked entries, NaN, an empty family); solve_ocp with the host kernels switched off
(ocp_interior._HOST = False, and riccati._HOST = False for the Riccati kernels too) on random stage-wise
QPs: constant and per-stage soft-constraint matrices, crossed bounds (infeasible rows), binding soft
constraints, one input, a model shared by the batch, a warm start, centred steps.
"""

from __future__ import annotations

import pytest
import torch

from tests.test_nonlinear_constraints import varying_qp
from tests.test_ocp import random_qp
from torch_mpcrl.qp import ocp_interior, polish, riccati, solve_ocp

DT = torch.float64


def packed(seed, Bsz=6, K=9):
    g = torch.Generator().manual_seed(seed)
    T, L = torch.rand(Bsz, K, generator=g, dtype=DT) + 0.1, torch.rand(Bsz, K, generator=g, dtype=DT) + 0.1
    dT, dL = torch.randn(Bsz, K, generator=g, dtype=DT), torch.randn(Bsz, K, generator=g, dtype=DT)
    M = (torch.rand(Bsz, K, generator=g, dtype=DT) > 0.3).to(DT)
    return T, L, dT, dL, M


def steps(monkeypatch, host, T, L, dT, dL, M):
    monkeypatch.setattr(ocp_interior, "_HOST", host)
    on = M > 0
    return ocp_interior._step(T, L, dT, dL, M, torch.cat([on, on], 1), with_mu=True)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_step_kernel_equals_the_torch_ratio_test_and_complementarity(monkeypatch, seed):
    T, L, dT, dL, M = packed(seed)
    dT[0] = dT[0].abs()  # a row whose step is not limited: alpha = 1
    dL[0] = dL[0].abs()
    dT[1, 2], M[1, 2] = -1e3, 0.0  # a masked entry does not limit the step
    (ah, mh), (at, mt) = steps(monkeypatch, True, T, L, dT, dL, M), steps(monkeypatch, False, T, L, dT, dL, M)
    assert ah[0] == at[0] == 1.0
    torch.testing.assert_close(ah, at, rtol=1e-15, atol=0)
    torch.testing.assert_close(mh, mt, rtol=1e-14, atol=0)
    a2, _ = ocp_interior._step(T, L, dT, dL, M, torch.cat([M > 0] * 2, 1))
    torch.testing.assert_close(a2, at, rtol=1e-15, atol=0)


def test_the_step_kernel_propagates_nan_and_takes_empty_families(monkeypatch):
    T, L, dT, dL, M = packed(3)
    M[2] = 1.0
    T[2, 4], dT[2, 4] = torch.nan, -1.0
    (ah, mh), (at, mt) = steps(monkeypatch, True, T, L, dT, dL, M), steps(monkeypatch, False, T, L, dT, dL, M)
    assert torch.isnan(ah[2]) and torch.isnan(at[2])
    torch.testing.assert_close(ah, at, rtol=1e-15, atol=0, equal_nan=True)
    torch.testing.assert_close(mh, mt, rtol=1e-14, atol=0, equal_nan=True)
    empty = [t[:, :0] for t in (T, L, dT, dL, M)]
    (ah, mh), (at, mt) = steps(monkeypatch, True, *empty), steps(monkeypatch, False, *empty)
    assert (ah == 1.0).all() and (at == 1.0).all() and (mh == 0.0).all() and (mt == 0.0).all()


def solve_both(monkeypatch, qp, riccati_too=True, **kw):
    out = []
    for host in (True, False):
        monkeypatch.setattr(ocp_interior, "_HOST", host)
        monkeypatch.setattr(riccati, "_HOST", host or not riccati_too)
        out.append(solve_ocp(qp, **kw))
    return out


def assert_same(h, t, tol=1e-10):
    assert h.status == t.status and h.iterations == t.iterations
    ok = torch.tensor([s == "solved" for s in h.status])
    for name, a, b in zip(h._fields[:-2], h[:-2], t[:-2], strict=True):
        a, b = a[ok], b[ok]
        assert torch.isfinite(a).all(), name
        err = float((a - b).abs().max()) if a.numel() else 0.0
        assert err <= tol * (1.0 + float(b.abs().max() if b.numel() else 0.0)), (name, err)


def shared_model(qp):
    """qp with one model A, B, c for the whole batch (leading dimension 1)."""
    return qp._replace(A=qp.A[:1], B=qp.B[:1], c=qp.c[:1])


CASES = {
    "constant C": lambda: random_qp(seed=0, Bsz=5),
    "per-stage C": lambda: varying_qp(seed=1, Bsz=4),
    "one input": lambda: random_qp(seed=2, Bsz=4, m=1),
    "shared model": lambda: shared_model(random_qp(seed=3, Bsz=5)),
    "shared per-stage C": lambda: shared_model(varying_qp(seed=4, Bsz=3)),
    "no bounds": lambda: random_qp(seed=5, Bsz=3, umax=float("inf")),
}


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("riccati_too", [False, True])
def test_solve_ocp_is_the_same_with_and_without_the_host_kernels(monkeypatch, case, riccati_too):
    qp = CASES[case]()
    h, t = solve_both(monkeypatch, qp, riccati_too)
    assert h.status == ["solved"] * qp.x0.shape[0]
    assert_same(h, t, 1e-10 if not riccati_too else 1e-9)


def test_infeasible_rows_and_binding_soft_constraints_as_in_torch(monkeypatch):
    qp = random_qp(seed=6, Bsz=4)
    lo = qp.u_lo.clone()
    lo[1, 2, 0] = 0.9  # above u_hi = 0.6
    qp = qp._replace(u_lo=lo, x0=10 * qp.x0, e=-1.0 * torch.ones_like(qp.e))
    h, t = solve_both(monkeypatch, qp)
    assert h.status == ["solved", "infeasible", "solved", "solved"]
    assert bool((h.sigma > 1e-3).any())  # soft constraints held with a slack
    assert_same(h, t, 1e-9)
    monkeypatch.setattr(ocp_interior, "_HOST", True)
    ph = polish(qp, h)
    monkeypatch.setattr(ocp_interior, "_HOST", False)
    monkeypatch.setattr(riccati, "_HOST", False)
    pt = polish(qp, t)
    ok = [0, 2, 3]
    torch.testing.assert_close(ph.u[ok], pt.u[ok], rtol=0, atol=1e-11)


def test_warm_start_and_centred_steps_as_in_torch(monkeypatch):
    qp = random_qp(seed=7, Bsz=4)
    near = solve_ocp(qp)
    moved = qp._replace(x0=qp.x0 + 1e-3)
    h, t = solve_both(monkeypatch, moved, start=near)
    assert h.status == ["solved"] * 4
    assert_same(h, t, 1e-9)
    h, t = solve_both(monkeypatch, qp, centring=0.1, max_iter=200)
    assert h.status == ["solved"] * 4
    assert_same(h, t, 1e-9)


def iterate(qp):
    """An interior iterate of qp (Mehrotra's start) packed as solve_ocp packs it."""
    v = ocp_interior._start(qp)
    blocks = ocp_interior._stage_blocks(qp)
    ocp_interior._mehrotra_start(qp, v, blocks)
    spans = ocp_interior._spans(v)
    T, L, M = ocp_interior._pack(v)
    ocp_interior._unpack(v, spans, T, L)
    v["_M"] = M
    return v, blocks, spans, (T, L, M)


@pytest.mark.parametrize("case", sorted(CASES))
def test_the_residual_and_newton_kernels_equal_the_torch_path(monkeypatch, case):
    qp = CASES[case]()
    v, blocks, spans, (T, L, M) = iterate(qp)
    out = {}
    for host in (True, False):
        monkeypatch.setattr(ocp_interior, "_HOST", host)
        res = ocp_interior._residuals(qp, v, blocks)
        W = M * L / T
        factors = ocp_interior._factor(qp, v, ocp_interior._views(spans, W, 1))
        rc = T * L - 0.1 * ocp_interior._mu(T, L, M)[:, None]
        out[host] = (
            res,
            ocp_interior._conv_terms(v, res),
            ocp_interior._newton(qp, v, res, rc, factors, W, (T, L, M), spans, blocks),
        )
    (rh, ch, nh), (rt, ct, nt) = out[True], out[False]
    assert "stats" in rh and "stats" not in rt
    for key in ("gx", "gu", "gN", "dyn", "p_hi", "p_lo", "p1", "pN"):
        torch.testing.assert_close(rh[key], rt[key], rtol=1e-13, atol=1e-13)
    for a, b in zip(ch, ct, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-13)
    for a, b in zip(nh, nt, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-11)


def test_the_update_kernel_keeps_done_rows_as_the_torch_path(monkeypatch):
    T, L, dT, dL, _ = packed(4)
    dT[1, 3] = torch.nan  # a done row's step that is not finite
    alpha = torch.tensor([0.5, 0.0, 1.0, 0.25, 0.9, 0.1], dtype=DT)
    done = torch.tensor([False, True, False, True, False, False])
    out = {}
    for host in (True, False):
        monkeypatch.setattr(ocp_interior, "_HOST", host)
        out[host] = ocp_interior._update((T.clone(), L.clone()), (dT, dL), alpha, done)
    for h, t, old in zip(out[True], out[False], (T, L), strict=True):
        torch.testing.assert_close(h, t, rtol=0, atol=0)
        torch.testing.assert_close(h[done], old[done], rtol=0, atol=0)
