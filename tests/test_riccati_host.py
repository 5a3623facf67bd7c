"""The compiled host path of the Riccati recursion (torch_mpcrl.qp._riccati_host) against the torch path.

References: riccati_factor / riccati_solve with the host path switched off (riccati._HOST = False), on
random stage-wise systems (shared and per-row data, fixed inputs, a stage whose factor fails and is
regularised), and solve_ocp with and without it.
"""

from __future__ import annotations

import pytest
import torch

from torch_mpcrl.qp import riccati, solve_ocp

DT = torch.float64


def system(seed, Bsz, N, n, m, shared=False, fixed=0.2):
    """A, B (1 or Bsz, N, .), Q, S, R (Bsz, N, .) of a positive definite stage Hessian, QN, a free mask and
    the linear terms."""
    g = torch.Generator().manual_seed(seed)
    rnd = lambda *s: torch.randn(*s, generator=g, dtype=DT)  # noqa: E731
    b = 1 if shared else Bsz
    A, Bm = 0.6 * rnd(b, N, n, n), rnd(b, N, n, m)
    M = rnd(Bsz, N, n + m, n + m)
    H = M @ M.mT + 0.1 * torch.eye(n + m, dtype=DT)
    Q, S, R = H[..., :n, :n], H[..., n:, :n], H[..., n:, n:]
    G = rnd(Bsz, n, n)
    QN = G @ G.mT
    free = (torch.rand(Bsz, N, m, generator=g, dtype=DT) > fixed).to(DT)
    lin = rnd(Bsz, N, n), free * rnd(Bsz, N, m), rnd(Bsz, n), rnd(Bsz, N, n)
    return (A, Bm, Q, S, R, QN, free), lin


def both(monkeypatch, data, lin):
    """(factors, (X, du, pi)) of the host path and of the torch path."""
    A, Bm, *_, free = data
    out = []
    for host in (True, False):
        monkeypatch.setattr(riccati, "_HOST", host)
        f = riccati.riccati_factor(*data)
        assert (f.host is not None) == host
        out.append((f, riccati.riccati_solve(f, A, Bm, *lin, free)))
    return out


def close(a, b, tol=1e-10):
    assert a.shape == b.shape
    scale = 1.0 + float(b.abs().max())
    assert float((a - b).abs().max()) <= tol * scale


def check(monkeypatch, data, lin):
    (fh, sh), (ft, st) = both(monkeypatch, data, lin)
    close(fh.P, ft.P)
    close(fh.K, ft.K)
    close(torch.stack(fh.L, 1), torch.stack(ft.L, 1))
    close(torch.stack(list(fh.Acl), 1), torch.stack(list(ft.Acl), 1))  # formed from K on the host path
    close(fh.AB, ft.AB, 0.0)
    for a, b in zip(sh, st, strict=True):
        close(a, b)
    return fh, ft


@pytest.mark.parametrize(
    "Bsz, N, n, m, shared",
    [(1, 1, 1, 1, False), (5, 7, 3, 1, True), (16, 20, 8, 4, True), (9, 4, 2, 3, False), (3, 12, 6, 6, True)],
)
def test_host_factor_and_solve_equal_the_torch_path(monkeypatch, Bsz, N, n, m, shared):
    data, lin = system(Bsz * 100 + N, Bsz, N, n, m, shared)
    check(monkeypatch, data, lin)


def test_shared_and_expanded_inputs_broadcast_as_in_torch(monkeypatch):
    Bsz, N, n, m = 6, 5, 4, 2
    (A, Bm, Q, S, R, QN, free), (q, r, qN, b) = system(3, Bsz, N, n, m, shared=True)
    # Q, R, QN shared by the batch (leading 1), S expanded from 1 (stride 0), the mask all free
    data = (
        A,
        Bm,
        Q[:1],
        S[:1].expand(Bsz, -1, -1, -1),
        R[:1],
        QN[:1].expand(Bsz, -1, -1),
        torch.ones(Bsz, N, m, dtype=DT),
    )
    check(monkeypatch, data, (q, r, qN[:1].expand(Bsz, -1), b[:1]))


def test_transposed_and_strided_data_as_in_torch(monkeypatch):
    (A, Bm, Q, S, R, QN, free), (q, r, qN, b) = system(8, 7, 6, 5, 3)
    tr = lambda t: t.mT.contiguous().mT  # noqa: E731  (same values, transposed strides, as C'WD gives)
    data = (tr(A), Bm, tr(Q), tr(S), tr(R), tr(QN), torch.stack([free, 1 - free], -1)[..., 0])
    assert not data[3].is_contiguous() and not data[6].is_contiguous()
    check(monkeypatch, data, (q[..., ::1], r, qN, b.mT.contiguous().mT))


def test_an_empty_batch_stays_empty(monkeypatch):
    (A, Bm, Q, S, R, QN, free), (q, r, qN, b) = system(7, 2, 3, 2, 1, shared=True)
    data, lin = (A, Bm, Q[:0], S[:0], R[:0], QN[:0], free[:0]), (q[:0], r[:0], qN[:0], b[:0])
    (fh, sh), (ft, st) = both(monkeypatch, data, lin)
    assert fh.P.shape == ft.P.shape == (0, 4, 2, 2)
    assert [t.shape for t in sh] == [t.shape for t in st]


def test_all_inputs_fixed_gives_zero_steps_of_the_inputs(monkeypatch):
    data, lin = system(4, 3, 5, 3, 2, fixed=2.0)  # free all 0
    fh, _ = check(monkeypatch, data, lin)
    A, Bm, *_, free = data
    _, du, _ = riccati.riccati_solve(fh, A, Bm, *lin, free)
    assert float(du.abs().max()) == 0.0


def test_a_failed_factor_is_regularised_for_the_whole_stage_as_in_torch(monkeypatch):
    Bsz, N, n, m = 4, 6, 3, 2
    (A, Bm, Q, S, R, QN, free), lin = system(5, Bsz, N, n, m, fixed=-1.0)  # all free
    k = 2  # row 1, stage k: input 1 costs nothing and moves nothing, so its pivot is exactly 0
    Bm, R, S = Bm.clone(), R.clone(), S.clone()
    Bm[1, k, :, 1] = 0.0
    R[1, k, 1, :], R[1, k, :, 1], S[1, k, 1] = 0.0, 0.0, 0.0
    assert int(torch.linalg.cholesky_ex(R[1, k])[1]) == 2  # its R_k is singular: pivot 2 is 0
    data = (A, Bm, Q, S, R, QN, free)
    monkeypatch.setattr(riccati, "_HOST", False)
    Re = R[:, k] + Bm[:, k].mT @ riccati.riccati_factor(*data).P[:, k + 1] @ Bm[:, k]
    assert bool((torch.linalg.cholesky_ex(Re)[1] != 0).any())  # the stage is regularised
    fh, ft = check(monkeypatch, data, lin)
    assert torch.isfinite(fh.K).all()
    eps = 1e-10 * (1.0 + Re[0].diagonal().abs().max())  # every row of the stage, the others too
    close(fh.L[k][0] @ fh.L[k][0].mT, Re[0] + eps * torch.eye(m, dtype=DT), 1e-14)


def test_an_indefinite_stage_gets_a_larger_regularisation_on_both_paths(monkeypatch):
    """R_k indefinite in one row (as rounding made it under barrier weights of 1e22 in the sweep): the
    first regularisation does not make it definite, the escalated one does; both paths alike, finite."""
    Bsz, N, n, m = 3, 5, 2, 2
    (A, Bm, Q, S, R, QN, free), lin = system(7, Bsz, N, n, m, fixed=-1.0)
    R = R.clone()
    k = 3
    R[2, k] = torch.tensor([[-4.0e5, 0.0], [0.0, 15.0]], dtype=DT)  # a negative eigenvalue of 1e5 its scale
    data = (A, Bm, Q, S, R, QN, free)
    fh, ft = check(monkeypatch, data, lin)
    assert torch.isfinite(fh.P).all() and torch.isfinite(ft.P).all()
    Lk = ft.L[k][2]
    Re = R[2, k] + Bm[2, k].mT @ ft.P[2, k + 1] @ Bm[2, k]
    shift = (Lk @ Lk.mT - Re).diagonal()
    # the factor is that of Re + eps I, eps grown from 1e-10 (1 + max |diag Re|) ~ 4e-5 by 100^5 to ~4e5
    eps = 1e-10 * (1.0 + float(Re.diagonal().abs().max())) * 100.0**5
    torch.testing.assert_close(shift, torch.full_like(shift, eps), rtol=1e-9, atol=0)
    # both paths say which row was regularised (the SQP's test of a strictly convex QP)
    assert fh.regularised.tolist() == ft.regularised.tolist() == [False, False, True]


def test_autograd_and_other_dtypes_take_the_torch_path(monkeypatch):
    data, lin = system(6, 3, 4, 2, 1)
    A, Bm, Q, *rest = data
    Qg = Q.clone().requires_grad_(True)
    f = riccati.riccati_factor(A, Bm, Qg, *rest)
    assert f.host is None and f.P.requires_grad
    with torch.no_grad():
        assert riccati.riccati_factor(A, Bm, Qg, *rest).host is not None
    assert riccati.riccati_factor(*(t.float() for t in data)).host is None
    # host-made factors in the torch form of the solve (its data in autograd): the closed loop formed there
    fh = riccati.riccati_factor(*data)
    q = lin[0].clone().requires_grad_(True)
    out = riccati.riccati_solve(fh, A, Bm, q, *lin[1:], rest[-1])
    assert out[0].requires_grad
    monkeypatch.setattr(riccati, "_HOST", False)
    ref = riccati.riccati_solve(riccati.riccati_factor(*data), A, Bm, *lin, rest[-1])
    for a, b in zip(out, ref, strict=True):
        close(a.detach(), b)


def random_ocp(seed=0, Bsz=5, N=8, n=3, m=2, umax=0.5):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g, dtype=DT)  # noqa: E731
    A = r(Bsz, N, n, n)
    A = 1.3 * A / torch.linalg.eigvals(A).abs().amax(-1)[..., None, None]
    M = r(Bsz, N, n + m, n + m)
    H = M @ M.mT + 0.1 * torch.eye(n + m, dtype=DT)
    lo, hi = torch.full((Bsz, N, m), -umax, dtype=DT), torch.full((Bsz, N, m), umax, dtype=DT)
    lo[:, 0, 0] = hi[:, 0, 0] = 0.1  # a fixed input
    return riccati.OCPQP(
        A, r(Bsz, N, n, m), 0.1 * r(Bsz, N, n), H[..., :n, :n], H[..., n:, :n], H[..., n:, n:], r(Bsz, N, n),
        r(Bsz, N, m), torch.eye(n, dtype=DT).expand(Bsz, n, n), torch.zeros(Bsz, n, dtype=DT), 3 * r(Bsz, n), lo, hi,
        r(2, n), r(2, m), 0.3 * torch.ones(Bsz, N, 2, dtype=DT), torch.tensor([2.0, 5.0], dtype=DT), r(1, n),
        0.1 * torch.ones(Bsz, 1, dtype=DT), torch.tensor([3.0], dtype=DT),
    )  # fmt: skip


def test_solve_ocp_is_the_same_with_and_without_the_host_path(monkeypatch):
    qp = random_ocp()
    sols = []
    for host in (True, False):
        monkeypatch.setattr(riccati, "_HOST", host)
        sols.append(solve_ocp(qp))
    (h, t) = sols
    assert h.status == t.status == ["solved"] * 5
    for a, b in ((h.x, t.x), (h.u, t.u), (h.pi, t.pi), (h.lam, t.lam)):
        close(a, b, 1e-8)
