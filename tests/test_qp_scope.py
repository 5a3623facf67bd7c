"""NativeQP over its whole stated scope, against cvxpy + Clarabel and central finite differences.

Every problem class the scope admits is either solved (checked against Clarabel's
solution of the same problem) or refused with a certified status in QPSolveError:
problems without constraints, infeasible and unbounded problems, problems whose
optimum is not unique, and one solver instance shared by several layers.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
import torch
from cvxpylayers.torch import CvxpyLayer

from torch_mpcrl.qp import NativeQP, QPSolveError

DT = torch.float64
TIGHT = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10}


def clarabel(prob, params, values):
    """Status, objective value and the variables' values of Clarabel's solve of ``prob``."""
    for p, v in zip(params, values):
        p.value = np.asarray(v, dtype=float)
    prob.solve(solver="CLARABEL", **TIGHT)
    return prob.status, prob.value


def t(values):
    return torch.tensor(np.asarray(values, dtype=float), dtype=DT)


def failed(layer, *args):
    """(rows, statuses) of the QPSolveError a layer call raises."""
    with pytest.raises(QPSolveError) as err:
        layer(*args)
    return err.value.rows, err.value.status


# ------------------------------------------------------------- no constraints
def test_problem_without_constraints_matches_clarabel_and_finite_differences():
    x, Q, c = cp.Variable(3), cp.Parameter((3, 3), PSD=True), cp.Parameter(3)
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, Q) + c @ x))
    layer = CvxpyLayer(prob, [Q, c], [x], solver=NativeQP())
    rng = np.random.default_rng(3)
    F = rng.normal(size=(3, 3))
    Q0, c0 = F @ F.T + np.eye(3), rng.normal(size=3)
    (sol,) = layer(t(Q0), t(c0))
    status, _ = clarabel(prob, [Q, c], [Q0, c0])
    assert status == "optimal"
    np.testing.assert_allclose(sol.numpy(), x.value, rtol=1e-7, atol=1e-9)
    Qt, ct = t(Q0).requires_grad_(True), t(c0).requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda Q_, c_: layer((Q_ + Q_.T) / 2, c_)[0], (Qt, ct), eps=1e-6, atol=1e-6, rtol=1e-4
    )


def test_singular_hessian_without_constraints_solved_or_unbounded():
    """H = [[1, 1], [1, 1]]: bounded iff c is in its range (c_0 = c_1)."""
    x, Q, c = cp.Variable(2), cp.Parameter((2, 2), PSD=True), cp.Parameter(2)
    prob = cp.Problem(cp.Minimize(cp.quad_form(x, Q) + c @ x))
    layer = CvxpyLayer(prob, [Q, c], [x], solver=NativeQP())
    ones = np.ones((2, 2))
    (sol,) = layer(t(ones), t([1.0, 1.0]))
    status, value = clarabel(prob, [Q, c], [ones, [1.0, 1.0]])
    assert status == "optimal"
    x.value = sol.numpy()
    assert prob.objective.value == pytest.approx(value, abs=1e-9)  # one of the optima
    # batch: row 1 has c outside the range of H: a descent direction without curvature
    rows, status = failed(layer, t([ones, ones]), t([[1.0, 1.0], [1.0, -1.0]]))
    assert (rows, status) == ([1], ["unbounded"])
    assert clarabel(prob, [Q, c], [ones, [1.0, -1.0]])[0] == "unbounded"


def test_equalities_only_unbounded_is_reported_not_returned():
    """min x0 s.t. x0 + x1 == p: x0 -> -inf along the equality."""
    x, p = cp.Variable(2), cp.Parameter()
    prob = cp.Problem(cp.Minimize(x[0]), [x[0] + x[1] == p])
    layer = CvxpyLayer(prob, [p], [x], solver=NativeQP())
    assert failed(layer, t(1.0)) == ([0], ["unbounded"])
    assert clarabel(prob, [p], [1.0])[0] == "unbounded"
    # the same structure with a cost that is constant on the equality: solved
    flat = cp.Problem(cp.Minimize(x[0] + x[1]), [x[0] + x[1] == p])
    (sol,) = CvxpyLayer(flat, [p], [x], solver=NativeQP())(t(1.0))
    assert float(sol.sum()) == pytest.approx(1.0, abs=1e-12)
    assert clarabel(flat, [p], [1.0]) == ("optimal", pytest.approx(1.0, abs=1e-8))


def test_all_variables_fixed_by_equalities():
    x, p = cp.Variable(2), cp.Parameter(2)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(x)), [x == p, x >= -5.0])
    (sol,) = CvxpyLayer(prob, [p], [x], solver=NativeQP())(t([[1.0, 2.0], [-1.0, 0.5]]))
    torch.testing.assert_close(sol, t([[1.0, 2.0], [-1.0, 0.5]]))


# --------------------------------------------------------------- infeasible
def test_infeasible_inequalities_are_reported_per_row():
    x, lo, hi = cp.Variable(2), cp.Parameter(), cp.Parameter()
    prob = cp.Problem(cp.Minimize(cp.sum_squares(x)), [x[0] + x[1] >= lo, x[0] + x[1] <= hi, x >= -1.0])
    layer = CvxpyLayer(prob, [lo, hi], [x], solver=NativeQP())
    lo_v, hi_v = [0.0, 1.0, 3.0, -3.0], [1.0, 0.0, 4.0, -2.5]  # rows 1 (lo > hi) and 3 (x >= -1) infeasible
    assert failed(layer, t(lo_v), t(hi_v)) == ([1, 3], ["infeasible", "infeasible"])
    for i in range(4):
        assert clarabel(prob, [lo, hi], [lo_v[i], hi_v[i]])[0] == ("infeasible" if i in (1, 3) else "optimal")
    (sol,) = layer(t([lo_v[0], lo_v[2]]), t([hi_v[0], hi_v[2]]))  # the feasible rows alone
    clarabel(prob, [lo, hi], [lo_v[2], hi_v[2]])
    np.testing.assert_allclose(sol[1].numpy(), x.value, atol=1e-8)


def test_infeasible_lp_is_reported():
    x, h = cp.Variable(3), cp.Parameter()
    prob = cp.Problem(cp.Minimize(x[0] - x[2]), [x >= 0, cp.sum(x) <= h])
    layer = CvxpyLayer(prob, [h], [x], solver=NativeQP())
    assert failed(layer, t([1.0, -1.0])) == ([1], ["infeasible"])
    assert clarabel(prob, [h], [-1.0])[0] == "infeasible"


def test_inconsistent_equalities_are_reported():
    x, f = cp.Variable(2), cp.Parameter(2)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(x)), [x[0] + x[1] == f[0], 2 * x[0] + 2 * x[1] == f[1]])
    layer = CvxpyLayer(prob, [f], [x], solver=NativeQP())
    assert failed(layer, t([[1.0, 2.0], [1.0, 3.0]])) == ([1], ["infeasible"])
    assert clarabel(prob, [f], [[1.0, 3.0]])[0] == "infeasible"


# ---------------------------------------------------------------- unbounded
def test_unbounded_lp_and_qp_with_inequalities_are_reported():
    x, p = cp.Variable(2), cp.Parameter()
    lp = cp.Problem(cp.Minimize(-x[0] - x[1]), [x[0] - x[1] <= p, x >= 0])
    assert failed(CvxpyLayer(lp, [p], [x], solver=NativeQP()), t([1.0, 2.0])) == ([0, 1], ["unbounded"] * 2)
    assert clarabel(lp, [p], [1.0])[0] == "unbounded"
    qp = cp.Problem(cp.Minimize(cp.square(x[0]) - x[1]), [x[0] <= p, x[1] >= x[0]])
    assert failed(CvxpyLayer(qp, [p], [x], solver=NativeQP()), t(1.0)) == ([0], ["unbounded"])
    assert clarabel(qp, [p], [1.0])[0] == "unbounded"


def test_infeasible_wins_over_a_ray():
    """Both a ray of descent (x1 -> -inf) and infeasible bounds on x0: infeasible."""
    x, p = cp.Variable(2), cp.Parameter()
    prob = cp.Problem(cp.Minimize(x[1]), [x[0] >= 1.0, x[0] <= p])
    assert failed(CvxpyLayer(prob, [p], [x], solver=NativeQP()), t(0.0)) == ([0], ["infeasible"])
    assert clarabel(prob, [p], [0.0])[0] == "infeasible"


# ------------------------------------------------------ non-unique optima
def test_lp_with_a_free_variable_without_cost():
    """min c0 x0 s.t. x0 >= p, x1 free and absent from the cost: x1 is arbitrary."""
    x, c, p = cp.Variable(2), cp.Parameter(2), cp.Parameter()
    con = x[0] >= p
    prob = cp.Problem(cp.Minimize(c @ x), [con])
    layer = CvxpyLayer(prob, [c, p], [x, con.dual_variables[0]], solver=NativeQP())
    sol, dual = layer(t([2.0, 0.0]), t(0.5))
    status, value = clarabel(prob, [c, p], [[2.0, 0.0], 0.5])
    assert status == "optimal"
    assert 2.0 * float(sol[0]) == pytest.approx(value, abs=1e-9)
    assert float(sol[0]) == pytest.approx(x.value[0], abs=1e-9)  # x0 is unique
    assert float(dual) == pytest.approx(float(con.dual_value), abs=1e-8)  # so is the multiplier


def test_lp_whose_optimal_set_is_unbounded():
    """min -x0 s.t. x0 <= p, x0 <= x1: optima x0 = p, x1 >= p (a ray of optima)."""
    x, p = cp.Variable(2), cp.Parameter()
    c1, c2 = x[0] <= p, x[0] - x[1] <= 0
    prob = cp.Problem(cp.Minimize(-x[0]), [c1, c2])
    layer = CvxpyLayer(prob, [p], [x, c1.dual_variables[0], c2.dual_variables[0]], solver=NativeQP())
    ps = [1.0, -2.0, 0.3]
    sol, y1, y2 = layer(t(ps))
    for i, pv in enumerate(ps):
        status, value = clarabel(prob, [p], [pv])
        assert status == "optimal"
        assert -float(sol[i, 0]) == pytest.approx(value, abs=1e-8)
        assert float(sol[i, 1]) >= pv - 1e-9  # feasible
        assert float(y1[i]) == pytest.approx(float(c1.dual_value), abs=1e-7)  # duals are unique
        assert float(y2[i]) == pytest.approx(float(c2.dual_value), abs=1e-7)
    # x0 = p is unique: its gradient is 1 (central finite differences)
    pt = t(ps).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p_: layer(p_)[0][:, 0], (pt,), eps=1e-6, atol=1e-6)


def test_qp_with_singular_hessian_and_a_face_of_optima():
    """A rank-one objective (x0 + x1 - 1)^2 + x2 over a box: optima x0 + x1 = 1, x2 = 0."""
    x, a = cp.Variable(3), cp.Parameter()
    prob = cp.Problem(cp.Minimize(cp.square(x[0] + x[1] - a) + x[2]), [x >= 0, x <= 2])
    layer = CvxpyLayer(prob, [a], [x], solver=NativeQP())
    (sol,) = layer(t([1.0, 3.0]))
    for i, av in enumerate([1.0, 3.0]):
        status, value = clarabel(prob, [a], [av])
        x.value = sol[i].numpy()
        assert status == "optimal"
        assert prob.objective.value == pytest.approx(value, abs=1e-8)
        assert max(float(np.abs(c.violation()).max()) for c in prob.constraints) <= 1e-9


def test_geometric_program_dual_as_in_cvxpylayers():
    """cvxpylayers' GP dual gradcheck: min 1/(x y) s.t. a x y <= b (log space: an LP with a
    line of optima)."""
    x, y = cp.Variable(pos=True), cp.Variable(pos=True)
    a, b = cp.Parameter(pos=True), cp.Parameter(pos=True)
    con = a * (x * y) <= b
    prob = cp.Problem(cp.Minimize(1 / (x * y)), [con])
    layer = CvxpyLayer(prob, [a, b], [x, y, con.dual_variables[0]], gp=True, solver=NativeQP())
    at, bt = torch.tensor(2.0, dtype=DT, requires_grad=True), torch.tensor(1.0, dtype=DT, requires_grad=True)
    x_opt, y_opt, dual = layer(at, bt)
    a.value, b.value = 2.0, 1.0
    prob.solve(solver="CLARABEL", gp=True)
    assert (x_opt * y_opt).item() == pytest.approx(float(x.value * y.value), rel=1e-8)  # x y = b / a
    assert dual.item() == pytest.approx(float(con.dual_value), rel=1e-6)
    assert torch.autograd.gradcheck(lambda a_, b_: layer(a_, b_)[2].sum(), (at, bt), atol=1e-6, rtol=1e-4)


@pytest.mark.filterwarnings("ignore:Solution may be inaccurate")
def test_random_problems_agree_with_clarabel_on_status_and_value():
    """Random LPs and QPs with singular Hessians, free variables and random right-hand sides:
    optimal, infeasible and unbounded rows in one batch."""
    rng = np.random.default_rng(7)
    seen = set()
    for n, m, r in [(3, 2, 0), (4, 5, 2), (3, 4, 1), (5, 3, 3), (4, 6, 0)]:
        x, c, h = cp.Variable(n), cp.Parameter(n), cp.Parameter(m)
        Q = cp.Parameter((n, n), PSD=True)
        A = rng.normal(size=(m, n)).round(1)
        A[:, 0] = 0.0  # a variable no constraint touches
        A[-1] = -A[-2]  # a pair of opposite rows: a slab, empty where its two bounds cross
        prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, Q) + c @ x), [A @ x <= h])
        # infeasible is decided on the constraints alone (where both the problem and its dual are
        # infeasible Clarabel may call the problem unbounded)
        feasibility = cp.Problem(cp.Minimize(0), [A @ x <= h])
        layer = CvxpyLayer(prob, [Q, c, h], [x], solver=NativeQP())
        rows = []
        for i in range(6):
            M = rng.normal(size=(r, n))
            cv = A.T @ rng.uniform(0, 1, m) if i % 2 else rng.normal(size=n)
            hv = A @ rng.normal(size=n) + rng.uniform(-0.5 if i % 3 == 0 else 0.0, 1.0, m)
            if i == 3:
                hv[-1] = -hv[-2] - 0.5
            rows.append((M.T @ M, cv, hv))
        batch = [t(np.stack(col)) for col in zip(*rows)]
        try:
            layer(*batch)
            bad = {}
        except QPSolveError as err:
            bad = dict(zip(err.rows, err.status))
        good = [i for i in range(6) if i not in bad]
        sol = layer(*[b[good] for b in batch])[0] if good else None
        for i, vals in enumerate(rows):
            status, value = clarabel(prob, [Q, c, h], vals)
            if clarabel(feasibility, [h], [vals[2]])[0].startswith("infeasible"):
                status = "infeasible"
            status = status.replace("_inaccurate", "")  # Clarabel's verdict at reduced accuracy
            seen.add(status)
            assert bad.get(i, "optimal") == status, (n, m, r, i)
            if status == "optimal":
                x.value = sol[good.index(i)].numpy()
                assert prob.objective.value == pytest.approx(value, abs=1e-7 * (1 + abs(value)))
                assert float(np.max(np.abs(prob.constraints[0].violation()))) <= 1e-8
    assert seen == {"optimal", "infeasible", "unbounded"}


def test_non_finite_data_is_reported():
    x, c = cp.Variable(2), cp.Parameter(2)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(x) + c @ x), [x >= -1.0])
    layer = CvxpyLayer(prob, [c], [x], solver=NativeQP())
    assert failed(layer, t([[1.0, 0.0], [np.nan, 0.0]])) == ([1], ["non_finite"])


# ------------------------------------------------------------ shared state
def test_one_instance_serves_two_layers():
    solver = NativeQP()
    x = cp.Variable(3)
    c = cp.Parameter(3)
    first = cp.Problem(cp.Minimize(cp.sum_squares(x) + c @ x), [x >= 0.5])
    second = cp.Problem(cp.Minimize(cp.sum_squares(x - 1.0) + c @ x), [cp.sum(x) == 1.0, x <= 0.4])
    layer1 = CvxpyLayer(first, [c], [x], solver=solver)
    layer2 = CvxpyLayer(second, [c], [x], solver=solver)
    layer3 = CvxpyLayer(first, [c], [x, first.constraints[0].dual_variables[0]], solver=solver)
    cv = np.array([1.0, -2.0, 0.5])
    ct = t(cv).requires_grad_(True)
    for _ in range(2):  # interleaved calls, each layer solving its own problem
        for layer, prob in ((layer1, first), (layer2, second), (layer3, first)):
            out = layer(ct)
            clarabel(prob, [c], [cv])
            np.testing.assert_allclose(out[0].detach().numpy(), x.value, atol=1e-8)
    grad2 = torch.autograd.grad(layer2(ct)[0].sum(), ct)[0]
    assert torch.autograd.gradcheck(lambda c_: layer1(c_)[0], (ct,), eps=1e-6, atol=1e-6)
    assert torch.autograd.gradcheck(lambda c_: layer2(c_)[0], (ct,), eps=1e-6, atol=1e-6)
    assert torch.isfinite(grad2).all()


def test_cone_dims_of_another_problem_are_refused():
    solver = NativeQP()
    x, c = cp.Variable(2), cp.Parameter(2)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(x) + c @ x), [x >= 0])
    layer = CvxpyLayer(prob, [c], [x], solver=solver)
    foreign = type(layer.ctx.cone_dims).__new__(type(layer.ctx.cone_dims))
    with pytest.raises(ValueError, match="not set up for"):
        solver.solve_torch_batch(None, t([[1.0, 1.0, 0.0]]), t(np.zeros((1, 2))), foreign, {}, False)
