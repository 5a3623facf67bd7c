"""The SQP's globalisation on a hard NLP (issue 23 item 3): the nonlinear cart pendulum with learned physics
at a state from which the pole cannot be caught within |u| <= 7.

The state and theta are those of the row that ended a training run with MPCSolveError at step 912
(`train.py --env cartpole --explore all --task-option prediction=nonlinear --task-option learn_physics=true
--task-option model_physics_scale=0.8`, the parameter-noise agent): the physics learnt down to 0.8 times
the true ones. At the solution 22 of the 30 inputs are on a bound and the QP with the exact Hessian is not
convex on all inputs, only on its active face. IPOPT from a rollout of the model is the reference.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_mpcrl.envs import make
from torch_mpcrl.mpc import MPCSolveError

STATE = [-0.15802864785681864, 2.292171462685335, 0.307039204914914, 0.2897631649936875]
THETA = [0.031320629787479494, 1.1414808371340335, -0.08007706098109546, 1.0598656919988376,
         -0.0018892583778191989, -0.0012895655192079799, 1.0004965302495903, 0.00646780962479383,
         -0.007106623000873258, -0.0002043038741159475, 1.0039417642816375, -0.03556890757970215,
         -0.037809587771927264, 0.012352232964704552, 0.003610046413427076, 0.13046120096397432,
         0.21524178204003835, 1.9212560668275838, 0.18519493563759992, 0.28615710433191105]  # fmt: skip


@pytest.fixture(scope="module")
def task():
    return make("cartpole", prediction="nonlinear", learn_physics=True, model_physics_scale=0.8)


def rollout(task, s, th):
    """The model's states under u = 0 from s, (N + 1, 4), and the inputs (N, 1)."""
    x = [s[0]]
    for _ in range(task.horizon):
        x.append(task.mpc.dynamics(x[-1][None], s.new_zeros(1, 1), th)[0])
    return torch.stack(x), s.new_zeros(task.horizon, 1)


def ipopt_cost(task, s, th, xs, us):
    """J of the same NLP (the cost without V0) by CasADi + IPOPT from the primal start (xs, us)."""
    ca = pytest.importorskip("casadi")  # the reference (dev extra)
    N, gamma, cfg = task.horizon, task.gamma, task.config
    W, P = task.stage_matrix(th).numpy()[0], task.terminal_weight()
    cm, pm, pl = (float(v) for v in th[0, 17:20])
    a, b, d, g, h = cm + pm, 0.5 * pm * pl, pm * pl * pl / 3.0, cfg.gravity, cfg.dt

    def ode(y, u):  # (37), as torch_mpcrl.envs._cartpole_dynamics.ode
        c, sn = ca.cos(y[2]), ca.sin(y[2])
        bc = b * c
        det = a * d - bc * bc
        r1, r2 = b * y[3] * y[3] * sn + u, b * g * sn
        return ca.vertcat(y[1], (d * r1 - bc * r2) / det, y[3], (a * r2 - bc * r1) / det)

    def rk4(x, u):
        k1 = ode(x, u)
        k2 = ode(x + 0.5 * h * k1, u)
        k3 = ode(x + 0.5 * h * k2, u)
        k4 = ode(x + h * k3, u)
        return x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)

    X, U = ca.SX.sym("X", 4, N + 1), ca.SX.sym("U", 1, N)
    ref = ca.vertcat(float(th[0, 16]), 0, 0, 0)
    J, con = 0, [X[:, 0] - s[0].numpy()]
    for k in range(N):
        z = ca.vertcat(X[:, k] - ref, U[:, k])
        J += gamma**k * ca.bilin(W, z, z)
        con.append(rk4(X[:, k], U[0, k]) - X[:, k + 1])
    e = X[:, N] - ref
    J += gamma**N * ca.bilin(P, e, e)
    opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.tol": 1e-10, "ipopt.sb": "yes",
            "ipopt.bound_relax_factor": 0.0}  # fmt: skip
    solver = ca.nlpsol("s", "ipopt", {"x": ca.vertcat(ca.vec(X), ca.vec(U)), "f": J, "g": ca.vertcat(*con)}, opts)
    lbx = np.r_[np.full(4 * (N + 1), -np.inf), np.full(N, -cfg.action_max)]
    ubx = np.r_[np.full(4 * (N + 1), np.inf), np.full(N, cfg.action_max)]
    r = solver(x0=np.r_[xs.numpy().ravel(), us.numpy().ravel()], lbx=lbx, ubx=ubx, lbg=0, ubg=0)
    assert solver.stats()["success"], solver.stats()["return_status"]
    return float(r["f"])


def test_the_rollout_retry_solves_what_the_cold_start_cannot(task):
    """From x_k = s the SQP runs out of its 50 iterations (IPOPT from there reports a local infeasibility);
    the retry from the model's rollout with 4x the iterations solves it, to IPOPT's cost from that rollout."""
    s, th = torch.tensor([STATE], dtype=torch.float64), torch.tensor([THETA], dtype=torch.float64)
    mpc = make("cartpole", prediction="nonlinear", learn_physics=True, model_physics_scale=0.8).mpc
    mpc.warm_start = False
    value = float(mpc.value(s, theta=th))
    assert mpc.solver_stats["retries"] == 1 and mpc.solver_stats["failures"] == 0
    ref = ipopt_cost(task, s, th, *rollout(task, s, th))
    assert abs((value - THETA[0]) - ref) <= 1e-8 * abs(ref)


def test_from_the_rollout_it_converges_in_few_iterations(task):
    """With the exact Hessian kept on the active face and the non-monotone line search: 26 SQP iterations
    (IPOPT 34; with the blocks projected and a monotone line search, 152)."""
    s, th = torch.tensor([STATE], dtype=torch.float64), torch.tensor([THETA], dtype=torch.float64)
    mpc = make("cartpole", prediction="nonlinear", learn_physics=True, model_physics_scale=0.8).mpc
    mpc.warm_start = False
    xs, us = rollout(task, s, th)
    value = float(mpc(s, theta=th, initial_guess=(xs[None], us[None])).value)
    assert mpc.solver_stats["retries"] == 0 and mpc.solver_stats["iterations"] <= 40
    assert abs((value - THETA[0]) - ipopt_cost(task, s, th, xs, us)) <= 1e-8 * abs(value)


def test_when_no_start_converges_the_error_names_the_row(task):
    """max_iter 5: the cold start and the rollout retry (20 iterations) both run out: MPCSolveError, row 0."""
    s, th = torch.tensor([STATE], dtype=torch.float64), torch.tensor([THETA], dtype=torch.float64)
    mpc = make("cartpole", prediction="nonlinear", learn_physics=True, model_physics_scale=0.8).mpc
    mpc.warm_start, mpc.solver_options["max_iter"] = False, 5
    with pytest.raises(MPCSolveError, match=r"batch rows \[0\].*max_iter") as err:
        mpc.value(s, theta=th)
    assert err.value.rows == [0] and err.value.status == ["max_iter"]
    assert mpc.solver_stats["retries"] == 1 and mpc.solver_stats["iterations"] == 25


def test_rows_with_non_finite_hessians_are_left_to_their_qp():
    """A row whose Hessian blocks are not finite (an iterate far out) is passed through unchanged (its QP then
    reports it), and eigh is never called on it (it raised LinAlgError in a training run); the other rows
    are convexified as without it."""
    from torch_mpcrl.mpc import sqp

    task = make("cartpole", prediction="nonlinear", learn_physics=True, model_physics_scale=0.8, horizon=10)
    mpc = task.mpc
    s = torch.tensor([STATE, STATE], dtype=torch.float64)
    th = torch.tensor([THETA, THETA], dtype=torch.float64)
    st = mpc._stages(th, None, None)
    it = sqp.rollout_start(st, s, 0, 0)
    d = sqp.hessians(sqp.derivatives(st, it.x, it.u, it.pi + 10.0, True, it.lam, it.lam_N))
    H_ref, HN_ref = sqp.convexified(st, it, d)
    assert not torch.equal(H_ref, d.H)  # the exact Hessian with these costates is not convex: changed
    H = d.H.clone()
    H[1, 3, 0, 0] = float("nan")
    H_got, HN_got = sqp.convexified(st, it, d._replace(H=H))
    assert torch.equal(H_got[0], H_ref[0]) and torch.equal(HN_got[0], HN_ref[0])
    assert torch.equal(H_got[1].nan_to_num(7.0), H[1].nan_to_num(7.0)) and torch.equal(HN_got[1], d.HN[1])
