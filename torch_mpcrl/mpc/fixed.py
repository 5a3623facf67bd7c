"""The MPC at fixed parameter rows (:meth:`MPC.at`): everything that depends on theta alone, once.

With theta fixed, the reduced QP (5)/(7) of every row (:mod:`torch_mpcrl.mpc.structured`)
is min 1/2 w'H w + g(s)'w s.t. C_S w = rhs_S(s, a) on its active set S, and the
unconstrained minimiser, the constraint residuals and the predicted trajectory are
affine in (s, a). :class:`FixedThetaMPC` forms those maps, the Cholesky factor of H and
the Schur complements of all constraint rows once; :func:`_solve_rows` then costs a few
batched products per call: the Schur solve of :func:`torch_mpcrl.qp.solve_on_active_set`
with its matrices formed in advance. Rows whose KKT check fails go to
:func:`_repair` (the active-set iteration and the fallback of the structured path).

One implementation over two array namespaces: ``_TORCH_OPS`` (torch) and, for at most
``HOST_ROWS`` rows on the CPU, ``_HOST_OPS`` (NumPy views of the same tensors, with the
kernels of :mod:`torch_mpcrl.mpc._host`): a small torch op costs ~5 us, a NumPy one ~1 us; an LQR
agent-step is 1.7-1.9x faster on it (benchmarks/README.md). The paths agree to 1e-12 (tests/test_structured.py).
"""

from __future__ import annotations

import contextlib
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any, TypeAlias, cast

import numpy as np
import torch

from torch_mpcrl.mpc import _host
from torch_mpcrl.mpc.problem import MPCSolveError, QuadraticCost, _as_batch, _check_weights, one_thread
from torch_mpcrl.mpc.sensitivity import _cost_jacobian, _cost_vector, _envelope_statistics, _statistics_tangent
from torch_mpcrl.mpc.structured import _fallback, program, warm_start
from torch_mpcrl.qp import active_order, solve_active_set

if TYPE_CHECKING:  # annotations only
    from torch_mpcrl.mpc.module import MPC

__all__ = ["FixedThetaMPC"]

HOST_ROWS = 512
"""FixedThetaMPC solves at most this many rows on the CPU in NumPy (benchmarks/README.md); 0 switches
the host form off (the tests and benchmarks/host_path.py compare the two forms this way)."""

_Array: TypeAlias = Any  # an array of the solve's namespace: a torch.Tensor, or an np.ndarray on the host path

_identity = lambda t: t  # noqa: E731
_TORCH_OPS = SimpleNamespace(
    xp=torch,
    array=_identity,
    tensor=_identity,
    baddbmm=torch.baddbmm,
    take=lambda x, i: torch.gather(x, 1, i),
    equal=torch.equal,
    quiet=contextlib.nullcontext,
)
_HOST_OPS = SimpleNamespace(
    xp=np,
    array=lambda t: t.numpy(),
    tensor=lambda a: None if a is None else torch.from_numpy(a),
    baddbmm=lambda c, a, b: c + a @ b,
    take=lambda x, i: x[np.arange(len(x))[:, None], i],
    equal=lambda x, y: x.shape == y.shape and bool((x == y).all()),  # np.array_equal's checks cost 3x more
    quiet=lambda: np.errstate(over="ignore", invalid="ignore"),
)


class FixedThetaMPC:
    """The MPC at fixed parameter rows: everything that depends on theta alone, once.

    Returned by :meth:`MPC.at`. With theta fixed, the reduced QP of every row is
    min 1/2 w'H w + g(s)'w s.t. C_S w = rhs_S(s, a) on its active set S, and the
    unconstrained minimiser, the constraint residuals and the predicted trajectory are
    affine in (s, a). Construction forms those affine maps, the Cholesky factor of H and
    the Schur complements of all constraint rows; :meth:`solve` then costs a few batched
    products per call. The active set of each row starts from the previous call's (its
    factorisation is reused while it does not change); a row whose exact KKT check
    fails goes through the primal-dual active-set iteration and, if needed, the
    interior-point fallback of :class:`MPC`. Values, actions and dV/dtheta equal those of
    :meth:`MPC.forward` (tested to 1e-12). Use it where theta stays fixed across many
    solves: within a batch of Algorithm 1, or for a rollout.

    Parameters
    ----------
    mpc : MPC
        An MPC with the structured native backend (no soft constraints).
    theta : torch.Tensor
        (R, p) parameter rows; row r of every later :meth:`solve` uses theta[r].

    Raises
    ------
    ValueError
        If the MPC uses another backend, or for a bad theta or cost (as :class:`MPC`).
    """

    qc: QuadraticCost | None  #: cost(theta) (set by _set_theta); None while update maps the references without it
    W: torch.Tensor
    P: torch.Tensor
    z_ref: torch.Tensor
    _J: torch.Tensor | None  #: d (cost data) / d theta, once formed
    _J_arr: np.ndarray | None  #: its NumPy form on the host path
    _ref_maps: tuple[torch.Tensor, ...] | None
    _maps: tuple[_Array, ...]
    _xi: _Array  #: the last solve's trajectories (R, n_xi), for policy_jacobian

    def __init__(self, mpc: MPC, theta: torch.Tensor) -> None:
        with one_thread():
            self._build(mpc, theta)

    def _build(self, mpc: MPC, theta: torch.Tensor) -> None:
        if not mpc.structured:
            raise ValueError(
                "MPC.at needs the structured native backend (MPC.structured is False): this MPC "
                f"uses backend {mpc.backend!r}; build it with backend='native' (no soft constraints, "
                "theta only in the cost)"
            )
        theta = _as_batch(theta, "theta", mpc.theta.numel(), mpc.theta.dtype, mpc.theta.device)
        R = theta.shape[0]
        self.mpc, self.rows = mpc, R
        prog = self.prog = program(mpc, theta.dtype, theta.device)
        self._arange = torch.arange(R, device=theta.device)
        self._masks: tuple | None = None  # (fixed, free rows, active equality rows)
        # few rows on the CPU: the per-call solve in NumPy (a small op costs ~1 us there, ~5 us in torch)
        self._host = theta.device.type == "cpu" and R <= HOST_ROWS
        self._ops = _HOST_OPS if self._host else _TORCH_OPS
        k = prog.k
        self._tol = float(mpc.solver_options.get("tol", 1e-10))
        # |h| <= h0max + |s|max * gsmax bounds the scale of the bound residuals
        self._h0max = float(prog.h0.abs().max()) if k else 0.0
        self._gsmax = float(prog.Gs.abs().sum(1).max()) if k else 0.0
        self._set_theta(theta)
        if mpc.cost_affine:
            self._check_affine()
            self._affine_refs = _reference_map(self)

    def _check_affine(self) -> None:
        """cost_affine: the Jacobian at the rows must be the one at other rows (a necessary condition)."""
        J = self._jacobian()
        theta = self.theta.detach()
        other = (theta + 0.37 * (1.0 + theta.abs())).requires_grad_(True)
        with torch.enable_grad():
            J2 = _cost_jacobian(self.mpc._cost(other, self.rows, check_weights=False), other)
        if not torch.allclose(J, J2, rtol=1e-12, atol=1e-12):
            raise ValueError(
                "cost_affine=True, but d cost(theta) / d theta changes with theta "
                f"(by up to {float((J - J2).abs().max()):.3g}); leave cost_affine False"
            )

    def _set_theta(self, theta: torch.Tensor, check: bool = True) -> None:
        """Everything that depends on theta: the weights' factorisations and the offsets.

        ``check=False`` skips the finiteness check of the cost data (the trainer's
        updates: a non-finite value still ends in MPCSolveError)."""
        mpc, prog, R = self.mpc, self.prog, self.rows
        if (affine := getattr(self, "_affine_refs", None)) is not None:  # only z_ref, x_ref, V0 move, affinely in theta
            self.theta = theta.detach()
            ops, (J, c) = self._ops, affine
            refs = c + (J @ ops.array(self.theta)[:, :, None])[:, :, 0]  # [z_ref, x_ref, V0] per row
            nz = self.z_ref.shape[1]
            self.z_ref, self.x_ref, self.V0 = (ops.tensor(a) for a in (refs[:, :nz], refs[:, nz:-1], refs[:, -1]))
            self.qc, self._vjp = None, False  # the cost is not evaluated: dV/dtheta uses the Jacobian
            self._set_offsets(refs)
            return
        if mpc.cost_affine and getattr(self, "_J", None) is not None:  # the Jacobian holds for every theta
            self.theta = theta.detach()
            with torch.no_grad():
                self.qc = mpc._cost(self.theta, R, check_weights=False, check_finite=check)
        else:
            self.theta = theta.detach().requires_grad_(True)
            with torch.enable_grad():  # the cost kept with its graph for dV/dtheta
                self.qc = mpc._cost(self.theta, R, check_weights=False, check_finite=check)
            self._J = self._J_arr = None
        W, z_ref, P, x_ref, V0 = (t.detach() for t in self.qc)
        self.z_ref, self.x_ref, self.V0 = z_ref, x_ref, V0
        self._vjp = False
        if getattr(self, "W", None) is not None and torch.equal(W, self.W) and torch.equal(P, self.P):
            self._set_offsets()  # the weights did not move (and were checked): H and its factorisations stay
            return
        _check_weights(W, P)
        H = prog.hessian(W, P)
        L, info = torch.linalg.cholesky_ex(H)
        if bool((info != 0).any()):
            rows = torch.nonzero(info != 0).flatten().tolist()
            raise ValueError(f"the reduced Hessian of the MPC is not positive definite in batch rows {rows}")
        self.W, self.P = W, P  # only now: the comparison above must see the weights H was formed from
        self._ref_maps = None
        self._v0_col = torch.tensor([W[0].numel() + z_ref.shape[1] + P[0].numel() + x_ref.shape[1]], device=W.device)
        self.H, self.L = H, L
        disc, N, k, m = prog.disc, prog.N, prog.k, prog.m
        R = self.rows
        # g = s @ Kg + kg, the slope of (5a) at the particular solution xi_p(s)
        WZ = torch.einsum("bij,kja->bkia", W, prog.Zz) * disc[:N, None, None]  # (R, N, n+m, d)
        PZ = torch.einsum("bij,ja->bia", P, prog.ZN) * disc[N]
        self.Kg = 2.0 * (torch.einsum("kin,bkia->bna", prog.Ys_z, WZ) + torch.einsum("in,bia->bna", prog.Ys_N, PZ))
        self.WZ, self.PZ = WZ, PZ
        Kw = -torch.cholesky_solve(self.Kg.mT, L).mT  # w_free = s @ Kw + kw
        C = prog.C  # (k + m, d): the bounds G, then u_0 = F w + u_0,p(s)
        self.HiC = torch.cholesky_solve(C.T.expand(R, -1, -1), L)  # (R, d, k + m)
        self.M = C @ self.HiC  # Schur complements of all constraint rows
        # affine maps of (s, a): the free trajectory xi_free and the residuals C w_free - rhs
        self.X = prog.Y_s.T + Kw @ prog.Z.T  # (R, n, n_xi)
        S_full = torch.cat([prog.Gs, prog.F_s])  # rhs = [h0; -F_c] - s @ S_full' + [0; a]
        top = Kw @ C.T + S_full.T  # (R, n, k + m)
        bottom = torch.cat([prog.G.new_zeros(m, k), -torch.eye(m, dtype=C.dtype, device=C.device)], 1)
        self.T = torch.cat([top, bottom.expand(R, m, k + m)], 1)  # (R, n + m, k + m)
        self.ZHiC = prog.Z @ self.HiC  # (R, n_xi, k + m)
        self._factor: tuple | None = None  # (active pattern, order, valid, Minv, M_S, ZHiC_S)
        self._set_offsets()

    def _set_offsets(self, refs: _Array | None = None) -> None:
        """The parts that move with the references and V0 only (cheap: used by :meth:`update`).

        kg, and so w_free, the free trajectory and the residuals, are affine in
        ref = [z_ref, x_ref] for fixed weights; the maps are formed with the weights.
        ``refs``: [z_ref, x_ref, V0] per row in the solve's array type, if at hand.
        """
        prog = self.prog
        if getattr(self, "_ref_maps", None) is None:
            c_ref = -2.0 * torch.cat([self.WZ.sum(1), self.PZ], 1)  # kg = kg_c + ref @ c_ref
            kg_c = 2.0 * (
                torch.einsum("ki,bkia->ba", prog.xic_z, self.WZ) + torch.einsum("i,bia->ba", prog.xic_N, self.PZ)
            )
            Hi_ref = -torch.cholesky_solve(c_ref.mT, self.L).mT  # kw = kw_c + ref @ Hi_ref
            kw_c = -torch.cholesky_solve(kg_c.unsqueeze(-1), self.L).squeeze(-1)
            const = torch.cat([prog.h0, -prog.F_c])
            self._kg_maps = (kg_c, c_ref)
            self._ref_maps = (
                (prog.xi_c + kw_c @ prog.Z.T).unsqueeze(1),
                Hi_ref @ prog.Z.T,  # x0 = x0_c + ref @ X_ref
                (kw_c @ prog.C.T - const).unsqueeze(1),
                Hi_ref @ prog.C.T,  # t0 = t0_c + ref @ T_ref
                _cost_vector(self.W, self.z_ref, self.P, self.x_ref, torch.zeros_like(self.V0)),
            )
            # the solve's form of the maps (NumPy views on the host path; X and T C-ordered, copied once per H)
            host = self._ref_maps + (self.X, self.T) if self._host else ()
            self._maps = tuple(np.ascontiguousarray(t.numpy()) for t in host) or self._ref_maps + (self.X, self.T)
            self._weights = (self._ops.array(self.W), self._ops.array(self.P))
        x0_c, X_ref, t0_c, T_ref, cw, X, T = self._maps
        ops = self._ops
        z_ref, x_ref = ops.array(self.z_ref), ops.array(self.x_ref)
        if refs is None:
            V0, ref = ops.array(self.V0), ops.xp.concatenate([z_ref, x_ref], 1)[:, None]
        else:  # [z_ref, x_ref] side by side already
            V0, ref = refs[:, -1], refs[:, None, :-1]
        x0 = ops.baddbmm(x0_c, ref, X_ref)  # (R, 1, n_xi)
        t0 = ops.baddbmm(t0_c, ref, T_ref)  # (R, 1, k + m)
        # value = (statistics of the solution) . (the cost data): [W, z_ref, P, x_ref, V0] weights
        if self._host:
            cw = cw.copy()
            cw[:, int(self._v0_col)] = V0
        else:
            cw = cw.index_copy(1, self._v0_col, V0[:, None])
        W, P = self._weights
        self._data = SimpleNamespace(x0=x0, X=X, t0=t0, T=T, W=W, z_ref=z_ref, P=P, x_ref=x_ref, cw=cw)

    def update(self, theta: torch.Tensor, validate: bool = True) -> None:
        """Move to new parameter rows (R, p), reusing the factorisations when the weights
        W(theta), P(theta) did not change (e.g. theta holding only references and V0).

        dV/dtheta after an update is a vector-Jacobian product through the cost (one
        backward per :meth:`solve`) instead of the Jacobian formed once, unless the
        MPC's cost is declared affine (``cost_affine``): then the Jacobian stays.
        """
        if validate:  # the trainer's rows are known to be valid (its update checks finiteness)
            theta = _as_batch(theta, "theta", self.mpc.theta.numel(), self.mpc.theta.dtype, self.W.device)
            if theta.shape[0] != self.rows:
                raise ValueError(f"theta must have {self.rows} rows; got {theta.shape[0]}")
        with one_thread():
            self._set_theta(theta, check=validate)
        self._vjp = not self.mpc.cost_affine

    @property
    def on_host(self) -> bool:
        """True when :meth:`solve` runs in NumPy with the Numba kernels (CPU, at most ``HOST_ROWS`` rows)."""
        return self._host

    @property
    def cost_jacobian(self) -> torch.Tensor | None:
        """d (W, z_ref, P, x_ref, V0) / d theta (R, O, p) once formed (by a ``theta_gradient`` solve, or
        at construction with ``cost_affine``; kept through :meth:`update` only then), else None."""
        return self._J

    @property
    def maps_references(self) -> bool:
        """True when :meth:`update` maps theta to [z_ref, x_ref, V0] without calling the cost
        (``cost_affine`` with weights that do not depend on theta)."""
        return getattr(self, "_affine_refs", None) is not None

    @property
    def active_set(self) -> torch.Tensor | None:
        """(R, k) bool: the input-bound rows of (5d) active at the last solve of R rows (the warm
        start of the next one, shared with the MPC's own solves of R rows)."""
        return warm_start(self.mpc, self.rows, self._arange.device)

    def policy_jacobian(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The policy u_0 = pi_theta(s) and its exact Jacobian d u_0 / d theta at the fixed rows.

        Parameters
        ----------
        state : torch.Tensor
            (R, n), row r at theta[r].

        Returns
        -------
        action : torch.Tensor
            (R, m) u_0 of (5), detached.
        jacobian : torch.Tensor
            (R, m, p) d u_0 / d theta: the implicit function theorem on the KKT system of the
            reduced QP on the solution's active set (exact where no bound is weakly active;
            there it is the derivative from the side of that active set).

        Raises
        ------
        ValueError
            For a bad state.
        MPCSolveError
            If a row is not solved.
        """
        _, u0, _ = self.solve(state)
        act_G = warm_start(self.mpc, self.rows, self._arange.device)  # the solve's active set
        assert act_G is not None  # every solve of these rows leaves it
        J = self._jacobian()  # outside no_grad: a backward through cost(theta)
        with torch.no_grad(), one_thread():
            return u0, _policy_jacobian(self, self._ops.tensor(self._xi), act_G, J)

    def _jacobian(self) -> torch.Tensor:
        """d (W, z_ref, P, x_ref, V0) / d theta per row, (R, O, p): one batched backward."""
        if self._J is None:
            self._J = _cost_jacobian(cast(QuadraticCost, self.qc), self.theta)  # qc: None only once _J is formed
        return self._J

    def solve(
        self,
        state: torch.Tensor,
        action: torch.Tensor | None = None,
        fixed: torch.Tensor | None = None,
        theta_gradient: bool = False,
        validate: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """V (5) and Q (7) rows at the fixed theta rows.

        Parameters
        ----------
        state : torch.Tensor
            (R, n).
        action : torch.Tensor, optional
            (R, m); ``fixed`` (R,) bool marks the rows that fix u_0 = a (Q rows,
            default all); the other rows give V and ignore their action.
        theta_gradient : bool
            Also return d value / d theta (R, p), exact by the envelope theorem.
        validate : bool
            Check shapes, dtypes, finiteness and the action bounds (skip only for
            inputs known to be valid, as the trainer's).

        Returns
        -------
        value : torch.Tensor
            (R,) V or Q, detached.
        action : torch.Tensor
            (R, m) u_0 (the given action on Q rows), detached.
        grad : torch.Tensor or None
            (R, p) when ``theta_gradient``.

        Raises
        ------
        ValueError
            For a bad shape, dtype, non-finite input or an action outside the bounds.
        MPCSolveError
            If a row is not solved (after the fallback and its retry).
        """
        mpc, prog, R = self.mpc, self.prog, self.rows
        m = prog.m
        if validate:
            state = _as_batch(state, "state", prog.n, self.W.dtype, self.W.device)
            if state.shape[0] != R:
                raise ValueError(f"state must have {R} rows (the rows of theta); got {state.shape[0]}")
        s = state.detach()
        if action is not None:
            a = action.detach()
            if fixed is None:
                fixed = torch.ones(R, dtype=torch.bool, device=s.device)
            if validate:
                a = _as_batch(a, "action", m, self.W.dtype, self.W.device).expand(R, m)
                if fixed.dtype != torch.bool or tuple(fixed.shape) != (R,):
                    raise ValueError(
                        f"fixed must be a bool tensor of shape ({R},); got {fixed.dtype} {tuple(fixed.shape)}"
                    )
                outside = ((a < mpc._u_min - 1e-9) | (a > mpc._u_max + 1e-9)).any(1) & fixed
                if bool(outside.any()):
                    raise ValueError(
                        f"action outside the input bounds in batch rows {torch.nonzero(outside).flatten().tolist()}"
                    )
        else:
            a, fixed = s.new_zeros(R, m), torch.zeros(R, dtype=torch.bool, device=s.device)
        ops = self._ops
        J = self._jacobian() if theta_gradient and not self._vjp else None
        with torch.no_grad(), one_thread(), ops.quiet():  # quiet: overflow is reported as MPCSolveError
            value, u0, stats, grad = map(ops.tensor, _solve_rows(self, s, a, fixed, J))
        if theta_gradient and self._vjp:
            assert self.qc is not None  # _vjp: updated without cost_affine, so the cost was evaluated
            flat = torch.cat([t.reshape(R, -1) for t in self.qc], 1)
            grad = (
                torch.autograd.grad(flat, self.theta, stats, retain_graph=True)[0]
                if flat.requires_grad
                else torch.zeros_like(self.theta)
            )
        if mpc.storage is not None:
            theta = self.theta if self.theta.requires_grad else self.theta.detach().requires_grad_(True)
            with torch.enable_grad():
                st = mpc.storage(theta, s)
            value = value - st.detach()
            if theta_gradient and st.requires_grad:
                (g_st,) = torch.autograd.grad(st.sum(), theta, allow_unused=True)
                grad = grad if g_st is None else grad - g_st
        return value, u0, grad


def _policy_jacobian(at: FixedThetaMPC, xi: torch.Tensor, act_G: torch.Tensor, J: torch.Tensor) -> torch.Tensor:
    """d u_0 / d theta (R, m, p) at the V rows' solutions xi (R, n_xi) on their active bounds act_G (R, k),
    J = d (cost data) / d theta (R, O, p).

    The implicit function theorem on the reduced QP's KKT system on the active set S:
    dw/dtheta = -Pi d(H w + g)/dtheta with Pi = H^-1 - H^-1 C_S' (C_S H^-1 C_S')^-1 C_S H^-1, and
    u_0 = F w + u_0,p(s), so row j of du_0/dtheta is -d/dtheta (grad (5a) . Z Pi F' e_j) at the
    fixed solution: the statistics' tangent along Z Pi F' (:func:`_statistics_tangent`) times
    d (cost data) / d theta.
    """
    prog, R, k = at.prog, at.rows, at.prog.k
    direction = at.ZHiC[:, :, k:]  # Z H^-1 F' (R, n_xi, m)
    act = torch.cat([act_G, act_G.new_zeros(R, prog.m)], 1)
    if bool(act.any()):
        _, order, _, Minv, M_S, ZHiC_S, singular = (torch.as_tensor(t) for t in _factorise(at, act))
        direction = direction - ZHiC_S @ (Minv @ M_S[:, k:, :].mT)  # minus Z H^-1 C_S' M_SS^-1 C_S H^-1 F'
    tangent = _statistics_tangent(prog, xi, direction.mT, at.W, at.z_ref, at.P, at.x_ref)  # (R, m, O)
    return -(tangent @ J)


def _reference_map(at: FixedThetaMPC) -> tuple[_Array, _Array] | None:
    """cost_affine with weights W, P that do not depend on theta (a zero Jacobian there, e.g.
    theta holding references and V0): the map ``[z_ref, x_ref, V0] = c + J theta`` per row,
    (J (R, n + m + n + 1, p), c (R, n + m + n + 1)) in the solve's array type, which lets
    :meth:`update` skip the cost function, its checks and the comparison of the weights
    (equal to evaluating the cost to rounding; exactly, where J selects entries of theta)."""
    J, qc = at._jacobian(), at.qc
    assert qc is not None  # at construction, the cost is evaluated
    R, nz, n = at.rows, qc.stage_ref.shape[1], qc.terminal_ref.shape[1]
    z_end, p_end = nz * nz + nz, nz * nz + nz + n * n  # the layout of _cost_vector: W, z_ref, P, x_ref, V0
    if bool(J[:, : nz * nz].any()) or bool(J[:, z_end:p_end].any()):  # d W / dtheta, d P / dtheta
        return None
    cols = torch.cat([torch.arange(nz * nz, z_end), torch.arange(p_end, p_end + n + 1)]).to(J.device)
    Jr = J[:, cols].contiguous()
    flat = torch.cat([t.detach().reshape(R, -1) for t in qc], 1)[:, cols]
    c = flat - (Jr @ at.theta.detach()[:, :, None])[:, :, 0]
    return (np.ascontiguousarray(Jr.numpy()), np.ascontiguousarray(c.numpy())) if at._host else (Jr, c)


def _factorise(at: FixedThetaMPC, act: torch.Tensor) -> tuple[_Array, ...]:
    """Schur system of the active rows ``act`` (R, k + m), compacted and inverted."""
    order, valid = active_order(act)
    valid = valid.to(at.W.dtype)
    Msub = at.M[at._arange[:, None, None], order[:, :, None], order[:, None, :]]
    Msub = Msub * (valid[:, :, None] * valid[:, None, :]) + torch.diag_embed(1.0 - valid)
    Minv, info = torch.linalg.inv_ex(Msub)
    M_S = torch.gather(at.M, 2, order[:, None, :].expand(-1, at.M.shape[1], -1))
    ZHiC_S = torch.gather(at.ZHiC, 2, order[:, None, :].expand(-1, at.ZHiC.shape[1], -1))
    dual = (order < at.prog.k) & (valid > 0)  # inequality multipliers, which must be >= 0
    parts = (act, order, dual, Minv * valid[:, :, None], M_S, ZHiC_S, info != 0)
    return tuple(np.ascontiguousarray(t.numpy()) for t in parts) if at._host else parts


def _solve_rows(
    at: FixedThetaMPC, s: torch.Tensor, a: torch.Tensor, fixed: torch.Tensor, J: torch.Tensor | None = None
) -> tuple[_Array, _Array, _Array, _Array | None]:
    """(value, u_0, envelope statistics, d value / d theta = statistics . J or None) for
    validated, detached inputs.

    The same arithmetic on torch tensors or, on the host path, NumPy views of them
    (``at._ops``) with the statistics and the correction's products compiled
    (:mod:`torch_mpcrl._host`); the results are in that form. The rare steps (a new
    active set's factorisation, the repair of rows failing the KKT check) run in torch.
    """
    mpc, prog, R, ops, d = at.mpc, at.prog, at.rows, at._ops, at._data
    k, m = prog.k, prog.m
    key = (R, s.device)
    xp, s, a = ops.xp, ops.array(s), ops.array(a)
    xi = ops.baddbmm(d.x0, s[:, None], d.X)[:, 0]  # free trajectory
    warm = mpc._warm.get(key)
    if warm is None or warm.shape != (R, k):
        warm = torch.zeros(R, k, dtype=torch.bool, device=key[1])
    if at._masks is None or at._masks[0] is not fixed:
        at._masks = (fixed, ops.array(~(fixed[:, None] & prog.u0_rows)), ops.array(fixed[:, None].expand(R, m)))
    _, free, eq = at._masks
    act = xp.concatenate([ops.array(warm) & free, eq], 1) if k else eq  # no bounds (the LQR): only u_0 = a
    tol = at._tol
    f = at._factor
    if f is None or not ops.equal(f[0], act):
        f = at._factor = _factorise(at, ops.tensor(act)) if bool(act.any()) else (act, None)
    if f[1] is None and not k:  # an unconstrained QP: the free minimiser is the solution
        mpc._warm[key] = warm  # (R, 0)
        return _solution(at, J, xi)
    res = ops.baddbmm(d.t0, xp.concatenate([s, a], 1)[:, None], d.T)[:, 0]  # C w_free - rhs
    if f[1] is not None:
        _, order, dual, Minv, M_S, ZHiC_S, singular = f
        mu = Minv @ ops.take(res, order)[:, :, None]  # (R, K, 1)
        if at._host:
            _host.subtract_bmv(xi, ZHiC_S, mu[:, :, 0])
            _host.subtract_bmv(res, M_S, mu[:, :, 0])
        else:
            xi = xi - (ZHiC_S @ mu)[:, :, 0]
            res = res - (M_S @ mu)[:, :, 0]
        neg = ((mu[:, :, 0] < -tol) & dual).any(1) | singular
    else:
        neg = np.zeros(R, dtype=bool) if at._host else torch.zeros(R, dtype=torch.bool, device=key[1])
    if k:
        tol_p = (tol * (1.0 + at._h0max)) + (tol * at._gsmax) * xp.amax(xp.abs(s), axis=1, keepdims=True)
        viol = ((res[:, :k] > tol_p) & free & ~act[:, :k]).any(1) | neg
    else:
        viol = neg
    ok = ~viol
    act_G = act[:, :k]
    if not bool(ok.all()):
        t = ops.tensor
        xi, act_G = map(ops.array, _repair(at, t(s), t(a), fixed, t(ok), t(xi), t(act_G), t(free), tol))
    mpc._warm[key] = ops.tensor(act_G)
    return _solution(at, J, xi)


def _solution(at: FixedThetaMPC, J: torch.Tensor | None, xi: _Array) -> tuple[_Array, _Array, _Array, _Array | None]:
    """(value, u_0, envelope statistics, d value / d theta or None) of the solved rows' trajectories xi."""
    prog, R, ops, d, xp = at.prog, at.rows, at._ops, at._data, at._ops.xp
    m = prog.m
    at._xi = xi
    # statistics d value / d (W, z_ref, P, x_ref, V0) at the optimum (envelope theorem)
    stats: _Array
    value: _Array
    grad: _Array | None
    if at._host:
        dt = d.cw.dtype  # the MPC's dtype
        if J is not None:
            if at._J_arr is None:
                at._J_arr = np.ascontiguousarray(J.numpy())
            Jh = at._J_arr
        else:
            Jh = np.empty((0, 0, 0), dtype=dt)
        stats, value = np.empty(d.cw.shape, dtype=dt), np.empty(R, dtype=dt)
        grad = np.empty((R, Jh.shape[2]), dtype=dt) if J is not None else np.empty((0, 0), dtype=dt)
        h = prog.host
        _host.statistics(
            xi, d.W, d.z_ref, d.P, d.x_ref, d.cw, h.disc_N, h.disc_last, h.n, h.m, h.nx, Jh, stats, value, grad
        )
        grad = grad if J is not None else None
    else:
        stats = _envelope_statistics(prog, xi, d.W, d.z_ref, d.P, d.x_ref)
        value = (stats * d.cw).sum(1)
        grad = None if J is None else torch.bmm(stats.unsqueeze(1), J).squeeze(1)
    if not bool(xp.isfinite(value).all()):  # NaN anywhere in xi reaches the value
        rows = torch.nonzero(~torch.isfinite(ops.tensor(value))).flatten().tolist()
        raise MPCSolveError(rows, ["non_finite"] * len(rows), f"MPC solution is not finite in batch rows {rows}")
    return value, xi[:, prog.nx : prog.nx + m], stats, grad


def _repair(
    at: FixedThetaMPC,
    s: torch.Tensor,
    a: torch.Tensor,
    fixed: torch.Tensor,
    ok: torch.Tensor,
    xi: torch.Tensor,
    act_G: torch.Tensor,
    free: torch.Tensor,
    tol: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows whose warm-started active set failed the KKT check: active-set iteration, fallback."""
    mpc, prog = at.mpc, at.prog
    rows = torch.nonzero(~ok).flatten()
    sr, ar, fr = s[rows], a[rows], fixed[rows]
    kg_c, c_ref = at._kg_maps
    ref = torch.cat([at.z_ref[rows], at.x_ref[rows]], 1)
    g = torch.einsum("bn,bna->ba", sr, at.Kg[rows]) + kg_c[rows] + torch.einsum("bi,bia->ba", ref, c_ref[rows])
    h = prog.h0 - sr @ prog.Gs.T
    f = ar - (sr @ prog.F_s.T + prog.F_c)
    exclude = ~free[rows]
    H = at.H[rows]
    w, lam, nu, act, ok_r = solve_active_set(
        H,
        g,
        prog.G,
        h,
        act_G[rows],
        prog.F,
        f,
        fr,
        exclude,
        tol=tol,
        iterations=int(mpc.solver_options.get("active_set_iterations", 8)),
    )
    if not bool(ok_r.all()):
        w, lam, nu, act = _fallback(mpc, prog, H, g, h, f, fr, exclude, ok_r, w, lam, nu, act, tol)
    xi, act_G = xi.clone(), act_G.clone()
    xi[rows] = sr @ prog.Y_s.T + prog.xi_c + w @ prog.Z.T
    act_G[rows] = act
    return xi, act_G
