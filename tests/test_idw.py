"""Tests for torch_mpcrl.idw (IDW interpolation/variance, eqs. 18-24, 27-28 of the paper)."""

import io

import numpy as np
import pytest
import torch

from torch_mpcrl.idw import IDWVariance, augment, rule_27, squared_distances, sums_27

WEIGHTINGS = ["exp", "inverse"]


@pytest.fixture(autouse=True, params=["host", "torch"])
def evaluation_path(request, monkeypatch):
    """Every test on both paths: without autograd on the CPU IDWVariance evaluates in blocks
    through NumPy + Numba (``_sums_host``); with autograd, or switched off, through torch."""
    monkeypatch.setattr(IDWVariance, "host_path", request.param == "host")
    return request.param


# ----------------------------------------------------------------- numpy reference
def np_scale(eta, lo, hi):
    """(18)"""
    return 2.0 / (hi - lo) * (eta - (hi + lo) / 2.0)


def np_selection(P, lo, hi, x, weighting, log_space=False):
    """(19)-(22) for one query x, straightforward; one-hot case handled explicitly."""
    d2 = ((np_scale(P, lo, hi) - np_scale(x, lo, hi)) ** 2).sum(-1)  # (19)
    if (d2 == 0).any():  # (22), first two cases
        v = (d2 == 0).astype(float)
        return v / v.sum()
    if log_space:  # only needed far away, where exp(-d^2) underflows
        lw = -np.log(d2) - (d2 if weighting == "exp" else 0.0)
        w = np.exp(lw - lw.max())
    else:
        w = 1.0 / d2 if weighting == "inverse" else np.exp(-d2) / d2  # (20) / (21)
    return w / w.sum()  # (22), third case


def np_r2(P, V, lo, hi, X, vh, weighting, log_space=False):
    """(23) and (24) for each query row of X."""
    vbar, r2 = [], []
    for x, h in zip(X, vh):
        v = np_selection(P, lo, hi, x, weighting, log_space)
        vbar.append((v * V).sum())
        r2.append((v * (V - h) ** 2).sum())
    return np.array(r2), np.array(vbar)


def make_data(rng, q, M, offset=0.0):
    lo = rng.uniform(-3.0, 1.0, q)
    hi = lo + rng.uniform(0.5, 4.0, q)
    P = rng.uniform(lo, hi, (M, q))
    V = offset + 3.0 * rng.normal(size=M)
    return lo, hi, P, V


def make_idw(lo, hi, P, V, weighting, max_samples=None):
    idw = IDWVariance(lo, hi, weighting=weighting, max_samples=max_samples or len(P))
    idw.add(P, V)
    return idw


def t(x, grad=False):
    return torch.tensor(np.asarray(x, dtype=np.float64), requires_grad=grad)


# ----------------------------------------------------------------- values vs numpy
@pytest.mark.parametrize("weighting", WEIGHTINGS)
def test_matches_numpy_reference_clustered(weighting):
    """Points in a corner of the box, 1e-3 of its width apart: near-cancellation everywhere."""
    rng = np.random.default_rng(7)
    q, M = 8, 40
    lo, hi = -np.ones(q), np.ones(q)
    P = 0.99 + 1e-3 * rng.random((M, q))
    V = rng.normal(size=M)
    idw = make_idw(lo, hi, P, V, weighting)
    X = np.vstack([0.99 + 1e-3 * rng.random((6, q)), P[:2] + 1e-9])
    vh = rng.normal(size=len(X))
    r2_ref, vbar_ref = np_r2(P, V, lo, hi, X, vh, weighting)
    np.testing.assert_allclose(idw(t(X), t(vh)).numpy(), r2_ref, rtol=1e-9)
    np.testing.assert_allclose(idw.interpolate(t(X)).numpy(), vbar_ref, rtol=1e-9)


@pytest.mark.parametrize("weighting", WEIGHTINGS)
@pytest.mark.parametrize("seed", range(4))
def test_matches_numpy_reference(weighting, seed):
    rng = np.random.default_rng(seed)
    q, M = int(rng.integers(1, 7)), int(rng.integers(1, 60))
    lo, hi, P, V = make_data(rng, q, M, offset=5.0)
    idw = make_idw(lo, hi, P, V, weighting)
    X = np.vstack([rng.uniform(lo - 1, hi + 1, (8, q)), P[: min(M, 3)], P[:1] + 1e-7])
    vh = 5.0 + rng.normal(size=len(X))
    r2_ref, vbar_ref = np_r2(P, V, lo, hi, X, vh, weighting)
    np.testing.assert_allclose(idw(t(X), t(vh)).numpy(), r2_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(idw.interpolate(t(X)).numpy(), vbar_ref, rtol=1e-12, atol=1e-12)
    v_ref = np.stack([np_selection(P, lo, hi, x, weighting) for x in X])
    np.testing.assert_allclose(idw.selection(t(X)).numpy(), v_ref, rtol=1e-10, atol=1e-14)
    # single query -> scalar output
    r_single = idw(t(X[0]), t(vh[0]))
    assert r_single.shape == () and abs(r_single.item() - r2_ref[0]) <= 1e-10 * max(1.0, r2_ref[0])


def test_fig1_shape():
    """Fig. 1: r^2 vanishes at the samples, is positive between them."""
    f = lambda x: np.sin(3.0 * x) + 0.5 * x  # noqa: E731
    xs = np.array([-1.8, -1.0, -0.3, 0.4, 1.1, 1.9])
    for weighting in WEIGHTINGS:
        idw = make_idw([-2.0], [2.0], xs[:, None], f(xs), weighting)
        r2_at = idw(t(xs[:, None]), t(f(xs)))
        assert (r2_at.abs() <= 1e-12).all()
        np.testing.assert_allclose(idw.interpolate(t(xs[:, None])).numpy(), f(xs), rtol=0, atol=1e-12)
        mid = (xs[1:] + xs[:-1]) / 2.0
        assert (idw(t(mid[:, None]), t(f(mid))) > 1e-4).all()
        grid = np.linspace(-2.0, 2.0, 401)  # smooth, finite bands everywhere
        assert torch.isfinite(idw(t(grid[:, None]), t(f(grid)))).all()


def test_sq_dist_accurate_near_points():
    """The expanded form |a|^2+|b|^2-2ab alone would lose all digits here."""
    rng = np.random.default_rng(3)
    b = t(0.99 + 0.01 * rng.random((20, 30)))  # |b|^2 ~ 30
    offset = 1e-7 * t(rng.normal(size=(20, 30)))
    a = b + offset
    d2, nearest = squared_distances(a, augment(b))
    exact = ((a - b) ** 2).sum(-1)  # ~3e-13, difference form
    np.testing.assert_allclose(torch.diagonal(d2).numpy(), exact.numpy(), rtol=1e-12)
    assert (nearest[:, 0] == torch.arange(20)).all()
    far = ((a[:, None] - b[None]) ** 2).sum(-1)
    np.testing.assert_allclose(d2.numpy(), far.numpy(), rtol=1e-9)


# ----------------------------------------------------------------- gradients (28)
def np_centred(P, V, lo, hi, x, vh, k, weighting):
    """sum_i v_i (e_i - e_k): same eta-gradient as r^2 (sum_i v_i = 1), but small near eta_k."""
    v = np_selection(P, lo, hi, x, weighting)
    e = (V - vh) ** 2
    return (v * (e - e[k])).sum()


def fd_grad(fun, x, h):
    return np.array([(fun(x + h * ei) - fun(x - h * ei)) / (2 * h) for ei in np.eye(len(x))])


@pytest.mark.parametrize("weighting", WEIGHTINGS)
@pytest.mark.parametrize("dist", [None, 1e-4, 1e-6])
def test_grad_eta_matches_finite_differences(weighting, dist):
    rng = np.random.default_rng(11)
    q, M = 5, 40
    lo, hi, P, V = make_data(rng, q, M, offset=10.0)
    idw = make_idw(lo, hi, P, V, weighting)
    k = 7
    if dist is None:
        x = rng.uniform(lo, hi)
        k = int(np.argmin(((np_scale(P, lo, hi) - np_scale(x, lo, hi)) ** 2).sum(-1)))
        h = 1e-6
    else:
        d = rng.normal(size=q)
        x, h = P[k] + dist * d / np.linalg.norm(d), dist * 1e-2
    vh = 10.7
    xt = t(x, grad=True)
    idw(xt, t(vh)).backward()
    g_fd = fd_grad(lambda y: np_centred(P, V, lo, hi, y, vh, k, weighting), x, h)
    assert np.isfinite(xt.grad.numpy()).all()
    err = np.abs(xt.grad.numpy() - g_fd).max() / np.abs(g_fd).max()
    assert err <= 1e-6, err


@pytest.mark.parametrize("weighting", WEIGHTINGS)
def test_grad_v_hat_matches_finite_differences(weighting):
    rng = np.random.default_rng(5)
    lo, hi, P, V = make_data(rng, 3, 25)
    idw = make_idw(lo, hi, P, V, weighting)
    X = np.vstack([rng.uniform(lo, hi, (5, 3)), P[:2], P[2:3] + 1e-6])
    vh = rng.normal(size=len(X))
    vt = t(vh, grad=True)
    idw(t(X), vt).sum().backward()
    h = 1e-5
    g_fd = (np_r2(P, V, lo, hi, X, vh + h, weighting)[0] - np_r2(P, V, lo, hi, X, vh - h, weighting)[0]) / (2 * h)
    np.testing.assert_allclose(vt.grad.numpy(), g_fd, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("weighting", WEIGHTINGS)
def test_eq28_chain_rule_through_predictor(weighting):
    """d r^2 / d theta with V_hat = V_hat(theta, s) (the MPC sensitivity in eq. 28)."""
    rng = np.random.default_rng(8)
    lo, hi, P, V = make_data(rng, 4, 30)  # eta = (theta_1, theta_2, s_1, s_2)
    idw = make_idw(lo, hi, P, V, weighting)
    s = rng.uniform(lo[2:], hi[2:])
    v_hat = lambda th, s, lib: lib.sin(th[0]) * s[0] + th[1] ** 2 - s[1]  # noqa: E731
    theta = rng.uniform(lo[:2], hi[:2])
    th = t(theta, grad=True)
    idw(torch.cat([th, t(s)]), v_hat(th, t(s), torch)).backward()
    fun = lambda th_: np_r2(P, V, lo, hi, [np.r_[th_, s]], [v_hat(th_, s, np)], weighting)[0][0]  # noqa: E731
    np.testing.assert_allclose(th.grad.numpy(), fd_grad(fun, theta, 1e-6), rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("weighting", WEIGHTINGS)
def test_gradcheck(weighting):
    rng = np.random.default_rng(2)
    lo, hi, P, V = make_data(rng, 3, 12)
    idw = make_idw(lo, hi, P, V, weighting)
    X = t(np.vstack([rng.uniform(lo, hi, (3, 3)), P[:1], P[1:2] + 1e-6]), grad=True)
    vh = t(rng.normal(size=5), grad=True)
    assert torch.autograd.gradcheck(idw, (X, vh), eps=1e-6, atol=1e-7, rtol=1e-5)
    assert torch.autograd.gradcheck(idw.interpolate, (X,), eps=1e-6, atol=1e-7, rtol=1e-5)


@pytest.mark.parametrize("evaluation_path", ["host"], indirect=True)  # it compares the two paths itself
@pytest.mark.parametrize("weighting", WEIGHTINGS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_host_path_equals_autograd_path(weighting, dtype, evaluation_path):
    """A run's data: points 1e-6..1e-2 apart (thousands of pairs in the cancellation zone of
    the expanded distance), queries among them, on them and far away, 37 rows (blocks of 16 and
    a rest), a data set not full (its buffers are views); the two paths agree to rounding."""
    rng = np.random.default_rng(11)
    q, M = 9, 700
    lo, hi = -np.ones(q), np.ones(q)
    centres = rng.uniform(-0.5, 0.5, (5, q))
    P = centres[rng.integers(0, 5, M)] + 10.0 ** rng.uniform(-6, -2, (M, 1)) * rng.normal(size=(M, q))
    P[1] = P[0]  # two coincident points
    V = rng.normal(size=M)
    idw = IDWVariance(lo, hi, weighting=weighting, max_samples=1000, dtype=dtype)
    idw.add(torch.tensor(P, dtype=dtype), torch.tensor(V, dtype=dtype))
    X = np.vstack([P[:3], P[10:30] + 1e-7 * rng.normal(size=(20, q)), rng.uniform(-1, 1, (12, q)), 40.0 * hi[None]])
    Xt, vh = torch.tensor(X, dtype=dtype), torch.tensor(rng.normal(size=len(X)), dtype=dtype)
    with torch.no_grad():
        host = idw(Xt, vh), idw.interpolate(Xt)
    ref = idw(Xt.clone().requires_grad_(), vh), idw.interpolate(Xt.clone().requires_grad_())
    rtol = 1e-11 if dtype == torch.float64 else 2e-4
    for h, r in zip(host, ref):
        assert h.dtype == dtype and torch.isfinite(h).all()
        np.testing.assert_allclose(h.numpy(), r.detach().numpy(), rtol=rtol, atol=rtol * 1e-3)
    with torch.no_grad():  # no queries: empty results, as on the autograd path
        assert idw(Xt[:0], vh[:0]).shape == (0,) and idw.interpolate(Xt[:0]).shape == (0,)
    # on stored points (22): one-hot at P[2], split between the coincident P[0] = P[1]
    tol = dict(rtol=rtol, atol=0)
    np.testing.assert_allclose(host[1][:3].numpy(), [(V[0] + V[1]) / 2, (V[0] + V[1]) / 2, V[2]], **tol)
    np.testing.assert_allclose(float(host[0][2]), (V[2] - float(vh[2])) ** 2, **tol)


# ----------------------------------------------------------------- no NaN / inf
@pytest.mark.parametrize("weighting", WEIGHTINGS)
def test_finite_at_points_and_far_away(weighting):
    rng = np.random.default_rng(4)
    lo, hi, P, V = make_data(rng, 3, 20)
    idw = make_idw(lo, hi, P, V, weighting)
    span = hi - lo
    # exactly at stored points; d^2 ~ 1e4 (exp(-d^2) underflows) and ~1e16 away
    X = np.vstack([P[:3], hi + 50.0 * span, lo - 5e7 * span])
    vh = rng.normal(size=len(X))
    Xt, vt = t(X, grad=True), t(vh, grad=True)
    r2 = idw(Xt, vt)
    r2.sum().backward()
    for z in (r2, Xt.grad, vt.grad, idw.interpolate(t(X)), idw.selection(t(X))):
        assert torch.isfinite(z).all()
    r2_ref, vbar_ref = np_r2(P, V, lo, hi, X, vh, weighting, log_space=True)
    np.testing.assert_allclose(r2.detach().numpy(), r2_ref, rtol=1e-9)
    np.testing.assert_allclose(idw.interpolate(t(X)).numpy(), vbar_ref, rtol=1e-9)
    # at a stored point: one-hot (22), zero eta-gradient, d/dV_hat = -2 (V_t,k - V_hat)
    np.testing.assert_allclose(Xt.grad[:3].numpy(), 0.0, atol=1e-12)
    np.testing.assert_allclose(vt.grad[:3].numpy(), -2.0 * (V[:3] - vh[:3]), rtol=1e-12)


def test_float32_is_finite():
    idw = IDWVariance([0.0, 0.0], [1.0, 1.0], dtype=torch.float32)
    idw.add(torch.rand(10, 2), torch.rand(10))
    x = torch.cat([idw.points[:2], torch.tensor([[1e3, 1e3]])]).requires_grad_()
    r2 = idw(x, torch.zeros(3))
    r2.sum().backward()
    assert r2.dtype == torch.float32 and torch.isfinite(r2).all() and torch.isfinite(x.grad).all()


# ----------------------------------------------------------------- data set, rule (27)
def test_rule27_hand_made_case():
    # 1-D, phi(eta) = eta - 1; stored phi = -1, -0.9, 1 => S = [4.01, 3.62, 7.61]
    idw = IDWVariance([0.0], [2.0], max_samples=3)
    assert idw.add([[0.0], [0.1], [2.0]], [10.0, 11.0, 12.0]) == (3, 0)
    np.testing.assert_allclose(idw.sum_d2.numpy(), [4.01, 3.62, 7.61], rtol=1e-12)
    # eta = 1.0 (phi 0): S_new = 1 + 0.81 + 1 = 2.81 < 3.62 -> dropped
    # eta = 1.9 (phi 0.9): S_new = 3.61 + 3.24 + 0.01 = 6.86 > 3.62 -> replaces eta = 0.1
    assert idw.add([[1.0], [1.9]], [20.0, 21.0]) == (0, 1)
    np.testing.assert_allclose(idw.points.numpy()[:, 0], [0.0, 1.9, 2.0])
    np.testing.assert_allclose(idw.targets.numpy(), [10.0, 21.0, 12.0])
    np.testing.assert_allclose(idw.sum_d2.numpy(), [7.61, 3.62, 4.01], rtol=1e-12)
    # the new point is used by the IDW functions right away
    assert idw.interpolate(torch.tensor([1.9])).item() == pytest.approx(21.0, abs=1e-12)
    # two replacements and a drop in one call: the second replaces the *new* argmin
    # stored phi = -1, -0.9, 0 => S = [1.01, 0.82, 1.81]; eta = 2 (phi 1): S_new = 8.61 -> slot 1,
    # then S = [5, 5, 2]; eta = 0.5 (phi -0.5): S_new = 2.75 > 2 -> slot 2, S = [4.25, 6.25, 2.5];
    # eta = 0.8 (phi -0.2): S_new = 2.17 < 2.5 -> dropped
    idw3 = IDWVariance([0.0], [2.0], max_samples=3)
    idw3.add([[0.0], [0.1], [1.0]], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(idw3.sum_d2.numpy(), [1.01, 0.82, 1.81], rtol=1e-12)
    assert idw3.add([[2.0], [0.5], [0.8]], [4.0, 5.0, 6.0]) == (0, 2)
    np.testing.assert_allclose(idw3.points.numpy()[:, 0], [0.0, 2.0, 0.5])
    np.testing.assert_allclose(idw3.targets.numpy(), [1.0, 4.0, 5.0])
    np.testing.assert_allclose(idw3.sum_d2.numpy(), [4.25, 6.25, 2.5], rtol=1e-12)
    # append up to M_max, then rule (27), within one call
    idw2 = IDWVariance([0.0], [2.0], max_samples=3)
    assert idw2.add([[0.0], [0.1], [2.0], [1.0], [1.9]], [10.0, 11.0, 12.0, 20.0, 21.0]) == (3, 1)
    assert torch.equal(idw2.points, idw.points) and torch.equal(idw2.targets, idw.targets)


def test_rule27_incremental_sums_and_bounded_size():
    rng = np.random.default_rng(6)
    q, m_max = 3, 30
    lo, hi = -np.ones(q), 2 * np.ones(q)
    idw = IDWVariance(lo, hi, max_samples=m_max)
    inserted = {}
    n_rep_total = 0
    for i in range(40):  # 1 to 25 points per call, 500 in all
        K = int(rng.integers(1, 26))
        X = rng.uniform(lo, hi, (K, q)) * (1.0 + i / 10.0)  # widen: replacements keep happening
        Vt = rng.normal(size=K)
        n_add, n_rep = idw.add(X, Vt)
        n_rep_total += n_rep
        assert 0 <= n_add + n_rep <= K and idw.n_points <= m_max
        inserted.update({tuple(x): v for x, v in zip(X, Vt)})
        phi = np_scale(idw.points.numpy(), lo, hi)  # incremental S == from scratch, all along
        S_scratch = ((phi[:, None] - phi[None]) ** 2).sum(-1).sum(1)
        np.testing.assert_allclose(idw.sum_d2[: idw.n_points].numpy(), S_scratch, rtol=1e-10)
    assert idw.n_points == m_max and n_rep_total > 10
    for x, v in zip(idw.points.numpy(), idw.targets.numpy()):  # points keep their own targets
        assert inserted[tuple(x)] == v
    # the cached scaled points used by the IDW functions follow the replacements
    X = rng.uniform(lo, hi, (4, q))
    r2_ref, _ = np_r2(idw.points.numpy(), idw.targets.numpy(), lo, hi, X, np.zeros(4), "exp")
    np.testing.assert_allclose(idw(t(X), torch.zeros(4)).numpy(), r2_ref, rtol=1e-10)


def test_state_dict_round_trip():
    rng = np.random.default_rng(9)
    lo, hi, P, V = make_data(rng, 4, 50)
    idw = IDWVariance(lo, hi, max_samples=30)
    idw.add(P, V)  # 30 appended, 20 through rule (27)
    buf = io.BytesIO()
    torch.save(idw.state_dict(), buf)
    buf.seek(0)
    other = IDWVariance(np.zeros(4), np.ones(4), max_samples=30)
    other.load_state_dict(torch.load(buf))
    for name in ["eta_min", "eta_max", "eta_data", "v_data", "count", "sum_d2"]:
        assert torch.equal(getattr(other, name), getattr(idw, name)), name
    X = t(rng.uniform(lo, hi, (6, 4)))
    assert torch.equal(other(X, torch.zeros(6)), idw(X, torch.zeros(6)))
    assert other.add(P[:5] + 0.01, V[:5]) == idw.add(P[:5] + 0.01, V[:5])
    assert torch.equal(other.sum_d2, idw.sum_d2)


def test_properties():
    idw = IDWVariance(np.zeros(3), np.ones(3), max_samples=10)
    assert idw.dim == 3 and idw.n_points == 0 and idw.points.shape == (0, 3)
    assert idw.add(np.full(3, 0.5), 2.0) == (1, 0)  # single point, scalar target
    assert idw.n_points == 1 and idw.points.shape == (1, 3) and idw.targets.tolist() == [2.0]
    assert idw.eta_data.dtype == torch.float64


# ----------------------------------------------------------------- errors
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(eta_min=np.zeros((2, 2)), eta_max=np.ones((2, 2))), "eta_min and eta_max.*Expected"),
        (dict(eta_min=np.zeros(2), eta_max=np.ones(3)), r"eta_min and eta_max.*Got: \(2,\) and \(3,\)"),
        (dict(eta_min=[0.0, 1.0], eta_max=[1.0, 1.0]), "eta_max must exceed eta_min.*Got"),
        (dict(eta_min=[0.0, np.nan], eta_max=[1.0, 1.0]), "finite.*Got"),
        (dict(eta_min=[0.0], eta_max=[np.inf]), "finite.*Got"),
        (dict(eta_min=[0.0], eta_max=[1.0], weighting="gauss"), "weighting.*Expected.*Got: 'gauss'"),
        (dict(eta_min=[0.0], eta_max=[1.0], max_samples=0), "max_samples.*Expected.*Got: 0"),
        (dict(eta_min=[0.0], eta_max=[1.0], max_samples=2.5), "max_samples.*Got: 2.5"),
    ],
)
def test_init_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        IDWVariance(**kwargs)


def test_call_errors():
    idw = IDWVariance(np.zeros(2), np.ones(2), max_samples=5)
    with pytest.raises(RuntimeError, match="no stored points"):
        idw(torch.zeros(1, 2), torch.zeros(1))
    with pytest.raises(ValueError, match=r"eta.*Expected: \(K, 2\).*Got: \(3, 3\)"):
        idw.add(np.zeros((3, 3)), np.zeros(3))
    with pytest.raises(ValueError, match=r"v_target.*Expected: \(3,\).*Got: \(2,\)"):
        idw.add(np.zeros((3, 2)), np.zeros(2))
    with pytest.raises(ValueError, match="finite.*Got"):
        idw.add(np.array([[0.0, np.nan]]), [1.0])
    with pytest.raises(ValueError, match="finite.*Got"):
        idw.add(np.zeros((1, 2)), [np.inf])
    assert idw.n_points == 0  # nothing was stored by the failed calls
    idw.add(np.random.default_rng(0).random((3, 2)), np.zeros(3))
    with pytest.raises(ValueError, match=r"eta.*Expected: \(Q, 2\).*Got: \(4, 3\)"):
        idw(torch.zeros(4, 3), torch.zeros(4))
    with pytest.raises(ValueError, match=r"v_hat.*Expected: \(4,\).*Got: \(3,\)"):
        idw(torch.zeros(4, 2), torch.zeros(3))
    with pytest.raises(ValueError, match=r"eta.*Got: \(2, 2, 2\)"):
        idw.interpolate(torch.zeros(2, 2, 2))


def test_non_finite_queries_are_refused_like_non_finite_data():
    idw = IDWVariance(np.zeros(2), np.ones(2))
    idw.add(np.random.default_rng(0).random((4, 2)), np.arange(4.0))
    for bad in (np.nan, np.inf, -np.inf):
        eta = torch.tensor([[0.5, 0.5], [bad, 0.5]], dtype=torch.float64)
        for call in (lambda: idw(eta, torch.zeros(2)), lambda: idw.interpolate(eta), lambda: idw.selection(eta)):
            with pytest.raises(ValueError, match="eta must be finite"):
                call()
        with pytest.raises(ValueError, match="v_hat must be finite"):
            idw(eta[:1], torch.tensor([bad]))
    assert torch.isfinite(idw(torch.full((1, 2), 0.5), torch.zeros(1))).all()


@pytest.mark.parametrize("dtype", [torch.int64, torch.int32, torch.bool, torch.complex128, "float64", np.float64])
def test_a_dtype_it_cannot_use_is_refused_at_construction(dtype):
    with pytest.raises(TypeError, match="real floating-point"):
        IDWVariance(np.zeros(2), np.ones(2), dtype=dtype)


def _rule27_reference(points, targets, new, new_targets, lo, hi):
    """Rule (27) from its definition, one candidate at a time, all sums from scratch."""
    pts, tgt = [list(p) for p in points], list(targets)
    for y, vy in zip(new, new_targets):
        phi = np_scale(np.array(pts), lo, hi)
        S = ((phi[:, None] - phi[None]) ** 2).sum(-1).sum(1)
        s_new = ((np_scale(y[None], lo, hi) - phi) ** 2).sum()
        k = int(np.argmin(S))
        if s_new > S[k]:
            pts[k], tgt[k] = list(y), vy
    return np.array(pts), np.array(tgt)


def test_rule27_one_call_equals_definition_with_repeated_slots():
    # many candidates in one call, spreading outwards, so the same slot is replaced more
    # than once within the call (the last candidate must hold it)
    rng = np.random.default_rng(11)
    lo, hi = -np.ones(2), np.ones(2)
    idw = IDWVariance(lo, hi, max_samples=6)
    first = rng.uniform(-0.2, 0.2, (6, 2))
    idw.add(first, np.arange(6.0))
    new = rng.uniform(-1, 1, (40, 2)) * np.linspace(0.5, 3.0, 40)[:, None]
    vals = 10.0 + np.arange(40.0)
    n_add, n_rep = idw.add(new, vals)
    ref_pts, ref_tgt = _rule27_reference(first, np.arange(6.0), new, vals, lo, hi)
    assert n_add == 0 and n_rep > 6  # more replacements than slots: some slot twice
    np.testing.assert_array_equal(idw.points.numpy(), ref_pts)
    np.testing.assert_array_equal(idw.targets.numpy(), ref_tgt)
    phi = np_scale(ref_pts, lo, hi)
    np.testing.assert_allclose(idw.sum_d2.numpy(), ((phi[:, None] - phi[None]) ** 2).sum(-1).sum(1), rtol=1e-10)


def _rule27_full_passes(pts, new):
    """Rule (27) with every sum recomputed after each replacement (the compiled full pass)."""
    q, M = pts.shape[0] - 2, pts.shape[1]
    S, slot_of = np.empty(M), np.full(len(new), -1)
    sigma, tau = np.zeros(q), 0.0
    for i in range(M):  # in the kernel's order
        sigma, tau = sigma + pts[:q, i], tau + pts[q, i]
    k = sums_27(pts, sigma, tau, S)
    for r, y in enumerate(new):
        y_sq = dot = 0.0
        for c in range(q):  # in the kernel's order
            y_sq, dot = y_sq + y[c] * y[c], dot + y[c] * sigma[c]
        if not M * y_sq - 2.0 * dot + tau > S[k]:
            continue
        sigma, tau = sigma + (y - pts[:q, k]), tau + (y_sq - pts[q, k])
        pts[:q, k], pts[q, k], pts[q + 1, k] = y, y_sq, 1.0
        slot_of[r] = k
        k = sums_27(pts, sigma, tau, S)
    return S, slot_of


@pytest.mark.parametrize("spread", [0.02, 0.3, 3.0])
def test_rule27_candidate_search_equals_full_passes(spread):
    """The compiled rule (27) evaluates only the slots that can be nearest to the centroid;
    its replacements and final sums must be those of a full pass after every replacement,
    to the bit, from clustered points like a trajectory's (few replacements) to spreading
    ones (the centroid moves far: new references)."""
    rng = np.random.default_rng(5)
    q, M = 9, 2000
    b = np.cumsum(rng.normal(scale=0.05, size=(M, q)), 0)  # a random walk: neighbours close
    b -= b.mean(0)
    new = b[rng.integers(0, M, 600)] + rng.normal(scale=spread, size=(600, q))
    pts = np.vstack([b.T, (b * b).sum(1), np.ones(M)])
    pts_ref = pts.copy()
    S, slot_of = np.empty(M), np.full(600, -1, dtype=np.int64)
    n_rep = rule_27(pts, new, S, slot_of)
    S_ref, slot_ref = _rule27_full_passes(pts_ref, new)
    assert n_rep == int((slot_ref >= 0).sum()) > 0
    np.testing.assert_array_equal(slot_of, slot_ref)
    np.testing.assert_array_equal(S, S_ref)
    np.testing.assert_array_equal(pts, pts_ref)
