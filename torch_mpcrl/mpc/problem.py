"""The problem data of the MPC (5)-(7), its errors, and the checks every solve path shares.

Data types: :class:`QuadraticCost` (the stage and terminal costs of (5a)),
:class:`SoftConstraints` ((5c)-(5d)), :class:`LinearModel` (5b) and :class:`Bounds`
((5c)-(5d) depending on theta), :class:`MPCSolution` (what a solve returns) and
:class:`MPCSolveError`. :func:`one_thread` is the context manager in which every
solve runs.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch

if TYPE_CHECKING:  # only for annotations; the solve paths get the MPC as an argument
    from torch_mpcrl.mpc.module import MPC

__all__ = ["QuadraticCost", "SoftConstraints", "LinearModel", "Bounds", "MPCSolution", "MPCSolveError", "one_thread"]


class QuadraticCost(NamedTuple):
    """Batched cost data of (5a); every field has a leading batch dimension B.

    l(x, u) = (z - stage_ref)' stage_weight (z - stage_ref),  z = [x; u];
    T(x) = (x - terminal_ref)' terminal_weight (x - terminal_ref); V0 = constant.
    """

    stage_weight: torch.Tensor  #: (B, n+m, n+m), positive definite
    stage_ref: torch.Tensor  #: (B, n+m)
    terminal_weight: torch.Tensor  #: (B, n, n), positive semidefinite
    terminal_ref: torch.Tensor  #: (B, n)
    constant: torch.Tensor  #: (B,)


class SoftConstraints(NamedTuple):
    """Polytopic constraints (5c) softened by slacks (5d) with linear penalties.

    C x_k + D u_k <= e + sigma_k for k < N and C_N x_N <= e_N + sigma_N, with
    sigma >= 0 and the penalties psi' sigma_k and psi_N' sigma_N in (5a).
    Leave C_N as None for no terminal constraint.
    """

    C: np.ndarray  #: (n_c, n)
    D: np.ndarray  #: (n_c, m)
    e: np.ndarray  #: (n_c,)
    psi: np.ndarray  #: (n_c,), >= 0
    C_N: np.ndarray | None = None  #: (n_cN, n)
    e_N: np.ndarray | None = None  #: (n_cN,)
    psi_N: np.ndarray | None = None  #: (n_cN,)


class MPCSolution(NamedTuple):
    """What one call of :class:`MPC` returns (batch-first)."""

    value: torch.Tensor  #: (B,) V_theta(s), or Q_theta(s, a) when an action was given
    action: torch.Tensor  #: (B, m) u_0, the policy pi_theta(s) (6)
    states: torch.Tensor  #: (B, N+1, n) predicted states
    inputs: torch.Tensor  #: (B, N, m) predicted inputs


class MPCSolveError(RuntimeError):
    """An MPC of the batch was not solved to tolerance.

    Attributes
    ----------
    rows : list[int]
        The failed batch rows.
    status : list[str]
        The solver's status for each failed row.
    """

    def __init__(self, rows: list[int], status: list[str], message: str) -> None:
        self.rows = list(rows)
        self.status = list(status)
        super().__init__(message)


class LinearModel(NamedTuple):
    """Batched prediction model (5b), ``x+ = A x + B u + c``; a leading batch dimension B."""

    A: torch.Tensor  #: (B, n, n)
    B: torch.Tensor  #: (B, n, m)
    c: torch.Tensor  #: (B, n)


class Bounds(NamedTuple):
    """Batched bounds of (5c)-(5d); entries left None keep the MPC's constant ones.

    ``u_min``/``u_max`` must be finite exactly where the MPC's constant input bounds
    are (which bounds exist is part of the problem's structure); ``e`` and ``e_N``
    are the right-hand sides of the soft constraints ``C x_k + D u_k <= e + sigma_k``
    and ``C_N x_N <= e_N + sigma_N``.
    """

    u_min: torch.Tensor | None = None  #: (B, m)
    u_max: torch.Tensor | None = None  #: (B, m)
    e: torch.Tensor | None = None  #: (B, n_c)
    e_N: torch.Tensor | None = None  #: (B, n_cN)


CostFn = Callable[[torch.Tensor], QuadraticCost]
ModelFn = Callable[[torch.Tensor], LinearModel]
BoundsFn = Callable[[torch.Tensor], Bounds]
StorageFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """Run the solver's small kernels on one intra-op thread, then restore the caller's count.

    Every solve of (5)-(7) runs inside it (and so may a caller's loop of solves: nested
    use costs nothing). On a shared machine, torch's default thread pool made these
    small batched kernels up to 40x slower than one thread (threads wake, spin and wait
    for microsecond-long operations); the batch dimension, not intra-op threads, is
    where this layer's parallelism lies. Costs ~2 us per call.

    Examples
    --------
    >>> import torch
    >>> with one_thread():
    ...     torch.get_num_threads()
    1
    """
    n = torch.get_num_threads()
    if n == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def _check_finite(value: torch.Tensor) -> None:
    """Never return a non-finite value: e.g. a state of 1e300 overflows the quadratic cost."""
    bad = ~torch.isfinite(value.detach())
    if bool(bad.any()):
        rows = torch.nonzero(bad).flatten().tolist()
        raise MPCSolveError(
            rows,
            ["non_finite"] * len(rows),
            f"MPC value is not finite in batch rows {rows} (inputs too large for float64?)",
        )


def _discounts(gamma: float, N: int, dtype: torch.dtype) -> torch.Tensor:
    """gamma^k for k = 0..N, the discount of (5a)."""
    return torch.as_tensor(gamma, dtype=dtype) ** torch.arange(N + 1, dtype=dtype)


def _psd_factor(P: torch.Tensor) -> torch.Tensor:
    """F with F'F = P for a PSD P (symmetric square root, allows singular P)."""
    evals, evecs = torch.linalg.eigh(P)
    return (evecs * evals.clamp(min=0).sqrt()[:, None, :]) @ evecs.mT


def _as_tensor(t: object, name: str, dtype: torch.dtype, device: torch.device | None = None) -> torch.Tensor:
    """Tensors pass; numpy arrays, lists and numbers become tensors of ``dtype``; else TypeError."""
    if isinstance(t, torch.Tensor):
        return t
    if isinstance(t, (str, bytes, dict)) or t is None:
        raise TypeError(f"{name} must be a torch.Tensor or an array of numbers; got {type(t).__name__}")
    try:
        arr = np.asarray(t)
    except Exception as err:
        raise TypeError(f"{name} must be a torch.Tensor or an array of numbers; got {type(t).__name__}") from err
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"{name} must be a torch.Tensor or an array of numbers; got an array of {arr.dtype}")
    return torch.as_tensor(arr, dtype=dtype, device=device)


def _as_batch(t: object, name: str, size: int, dtype: torch.dtype, device: torch.device | None = None) -> torch.Tensor:
    """``t`` as (B, size) rows of ``dtype`` (on ``device``, if given), checked; ValueError naming ``name``."""
    t = _as_tensor(t, name, dtype, device)
    given = tuple(t.shape)
    if device is not None and t.device != device:
        raise ValueError(
            f"{name} is on {t.device}, the MPC on {device}: move the input with .to({str(device)!r}) or the MPC "
            f"with mpc.to({str(t.device)!r}) (its theta and model follow)"
        )
    if not t.is_floating_point():
        raise ValueError(f"{name} must be a floating tensor of dtype {dtype}; got {t.dtype}")
    if t.dtype != dtype:
        raise ValueError(f"{name} must have dtype {dtype} (the MPC's dtype); got {t.dtype}")
    if t.dim() == 1:
        t = t.unsqueeze(0)
    if t.dim() != 2 or t.shape[1] != size:
        raise ValueError(f"{name} must have shape (B, {size}) or ({size},); got {given}")
    if t.shape[0] == 0:
        raise ValueError(f"{name} must have at least one row; got shape {given}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite; got NaN or inf")
    return t


def _check_soft(soft: SoftConstraints, n: int, m: int) -> SoftConstraints:
    C, D = np.atleast_2d(np.asarray(soft.C, float)), np.atleast_2d(np.asarray(soft.D, float))
    e, psi = np.asarray(soft.e, float).reshape(-1), np.asarray(soft.psi, float).reshape(-1)
    n_c = C.shape[0]
    if C.shape != (n_c, n) or D.shape != (n_c, m) or e.shape != (n_c,) or psi.shape != (n_c,):
        raise ValueError(
            f"soft constraints must have C ({n_c}, {n}), D ({n_c}, {m}), e and psi ({n_c},); "
            f"got {C.shape}, {D.shape}, {e.shape}, {psi.shape}"
        )
    if np.any(psi < 0):
        raise ValueError("soft-constraint penalties psi must be >= 0")
    if soft.C_N is None:
        return SoftConstraints(C, D, e, psi)
    C_N = np.atleast_2d(np.asarray(soft.C_N, float))
    e_N, psi_N = np.asarray(soft.e_N, float).reshape(-1), np.asarray(soft.psi_N, float).reshape(-1)
    if C_N.shape[1] != n or e_N.shape != (C_N.shape[0],) or psi_N.shape != (C_N.shape[0],):
        raise ValueError("terminal soft constraints must have C_N (n_cN, n), e_N and psi_N (n_cN,)")
    if np.any(psi_N < 0):
        raise ValueError("terminal penalties psi_N must be >= 0")
    return SoftConstraints(C, D, e, psi, C_N, e_N, psi_N)


BACKENDS = ("native", "native-layer", "diffcp", "sparse", "ocp")


def _choose_backend(
    backend: str | None, soft: SoftConstraints | None, model: ModelFn | None, bounds: BoundsFn | None
) -> str:
    """The backend that solves (5): the requested one, or a ValueError that says why not.

    ``None`` chooses: ``"ocp"`` (the stage-wise Riccati core) when theta enters the model
    or the bounds (the constraint matrix then varies row by row), else ``"native-layer"`` with soft
    constraints (the slacks have no curvature, so the structured reduction's Hessian
    would be singular), else ``"native"``.
    """
    varying = [name for name, fn in (("model", model), ("bounds", bounds)) if fn is not None]
    if backend is None:
        return "ocp" if varying else ("native-layer" if soft is not None else "native")
    if backend not in BACKENDS:
        raise ValueError(
            f"backend must be 'native', 'native-layer', 'diffcp', 'sparse', 'ocp' or None; got {backend!r}"
        )
    if varying and backend not in ("sparse", "ocp"):
        raise ValueError(
            f"backend {backend!r} needs constraints that do not depend on theta, but theta enters "
            f"the {' and the '.join(varying)} ({'=, '.join(varying)}=); use backend='ocp' "
            "(or 'sparse', or None to choose)"
        )
    if backend == "native" and soft is not None:
        raise ValueError(
            "backend 'native' (the structured reduction) cannot solve soft constraints: the slacks "
            "have no curvature and its reduced Hessian would be singular; use backend='native-layer' "
            "(or 'ocp', 'diffcp', 'sparse', or None to choose)"
        )
    return backend


def _check_problem(
    A: np.typing.ArrayLike,
    B: np.typing.ArrayLike,
    horizon: int,
    gamma: float,
    c: np.typing.ArrayLike | None,
    u_min: np.typing.ArrayLike | None,
    u_max: np.typing.ArrayLike | None,
    theta0: np.typing.ArrayLike,
    theta_names: Sequence[str] | None,
    soft: SoftConstraints | None,
    dtype: torch.dtype,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, torch.Tensor, list[str], SoftConstraints | None]:
    """The constant data of (5) checked and normalised: (A, B, c, u_min, u_max, theta0, names, soft)."""
    A = np.atleast_2d(np.asarray(A, dtype=float))
    B = np.atleast_2d(np.asarray(B, dtype=float))
    n, m = B.shape
    if A.shape != (n, n):
        raise ValueError(f"A must have shape ({n}, {n}) to match B {B.shape}; got {A.shape}")
    if int(horizon) != horizon or horizon < 1:
        raise ValueError(f"horizon must be an integer >= 1; got {horizon}")
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must lie in (0, 1]; got {gamma}")
    c = np.zeros(n) if c is None else np.asarray(c, dtype=float).reshape(-1)
    if c.shape != (n,):
        raise ValueError(f"c must have shape ({n},); got {c.shape}")
    for name, value in (("A", A), ("B", B), ("c", c)):
        if not np.isfinite(value).all():
            raise ValueError(f"{name} of the prediction model must be finite; got NaN or inf in {name}")
    u_min, u_max = _check_input_bounds(u_min, u_max, m)
    theta0_t, names = _check_theta0(theta0, theta_names, dtype)
    if soft is not None:
        soft = _check_soft(soft, n, m)
    return A, B, c, u_min, u_max, theta0_t, names, soft


def _check_input_bounds(
    u_min: np.typing.ArrayLike | None, u_max: np.typing.ArrayLike | None, m: int
) -> tuple[np.ndarray, np.ndarray]:
    """The input bounds (5d) as (m,) arrays (None: unbounded), checked: shape, no NaN, u_min <= u_max."""
    lo = np.full(m, -np.inf) if u_min is None else np.asarray(u_min, float).reshape(-1)
    hi = np.full(m, np.inf) if u_max is None else np.asarray(u_max, float).reshape(-1)
    if lo.shape != (m,) or hi.shape != (m,):
        raise ValueError(f"u_min and u_max must have shape ({m},); got {lo.shape}, {hi.shape}")
    if np.isnan(lo).any() or np.isnan(hi).any():
        raise ValueError(f"u_min and u_max must not be NaN (use -inf/inf for no bound); got {lo}, {hi}")
    if np.any(lo > hi):
        raise ValueError(f"u_min must be <= u_max; got {lo} > {hi}")
    return lo, hi


def _check_theta0(
    theta0: np.typing.ArrayLike, theta_names: Sequence[str] | None, dtype: torch.dtype
) -> tuple[torch.Tensor, list[str]]:
    """theta0 as a finite (p,) tensor of ``dtype`` and its p names (default ``theta_0, ...``)."""
    theta0_t = torch.as_tensor(np.asarray(theta0, dtype=float), dtype=dtype).reshape(-1)
    if not torch.isfinite(theta0_t).all():
        raise ValueError("theta0 must be finite")
    names = list(theta_names) if theta_names is not None else [f"theta_{i}" for i in range(theta0_t.numel())]
    if len(names) != theta0_t.numel():
        raise ValueError(f"theta_names must have {theta0_t.numel()} entries; got {len(names)}")
    return theta0_t, names


def _check_solver_options(options: dict[str, Any]) -> None:
    known = ("tol", "max_iter", "active_set_iterations", "fallback", "warm_start")
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise ValueError(f"unknown solver_options {unknown}; expected {', '.join(known)}")
    if not isinstance(options.get("warm_start", False), bool):
        raise ValueError(f"solver_options['warm_start'] must be True or False; got {options['warm_start']!r}")
    if options.get("fallback", "daqp") not in ("daqp", "ipm"):  # unset: DAQP on the CPU, the interior point elsewhere
        raise ValueError(f"solver_options['fallback'] must be 'daqp' or 'ipm'; got {options['fallback']!r}")


def _batch_inputs(
    mpc: MPC, state: torch.Tensor, action: torch.Tensor | None, theta: torch.Tensor | None, fixed: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor, torch.Tensor | None, int, bool]:
    """The inputs of one solve checked and broadcast: (state, action, theta, fixed, B, unbatched)."""
    n, m = mpc.n_state, mpc.n_action
    dtype = mpc.theta.dtype
    device = mpc.theta.device
    state = _as_tensor(state, "state", dtype, device)
    unbatched = state.dim() == 1
    state = _as_batch(state, "state", n, dtype, device)
    batch = [state.shape[0]]
    if action is not None:
        action = _as_batch(action, "action", m, dtype, device)
        batch.append(action.shape[0])
    theta = mpc.theta if theta is None else theta
    theta = _as_batch(theta, "theta", mpc.theta.numel(), dtype, device)
    batch.append(theta.shape[0])
    B = max(batch)
    if any(b not in (1, B) for b in batch):
        raise ValueError(f"batch sizes of state, action and theta must agree or be 1; got {batch}")
    state = state.expand(B, n)
    theta = theta.expand(B, -1)
    if fixed is not None:
        if action is None:
            raise ValueError("fixed needs an action")
        fixed = torch.as_tensor(fixed, device=state.device)
        if fixed.dtype != torch.bool or fixed.shape != (B,):
            raise ValueError(f"fixed must be a bool tensor of shape ({B},); got {fixed.dtype} {tuple(fixed.shape)}")
    if action is not None:
        action = action.expand(B, m)
    if action is not None and mpc._bounds_fn is None:
        outside = ((action < mpc._u_min - 1e-9) | (action > mpc._u_max + 1e-9)).any(1)
        if fixed is not None:
            outside &= fixed
        if bool(outside.any()):
            rows = torch.nonzero(outside).flatten().tolist()
            raise ValueError(f"action outside the input bounds in batch rows {rows}")
    return state, action, theta, fixed, B, unbatched


def _evaluate_cost(
    cost: Callable, theta: torch.Tensor, B: int, n: int, m: int, check_weights: bool = True, check_finite: bool = True
) -> QuadraticCost:
    """``cost(theta)`` as a :class:`QuadraticCost`, its shapes (and finiteness, weights) checked."""
    qc = QuadraticCost(*cost(theta))
    expected = {
        "stage_weight": (B, n + m, n + m),
        "stage_ref": (B, n + m),
        "terminal_weight": (B, n, n),
        "terminal_ref": (B, n),
        "constant": (B,),
    }
    for name, shape in expected.items():
        t = getattr(qc, name)
        if tuple(t.shape) != shape:
            raise ValueError(f"cost(theta).{name} must have shape {shape}; got {tuple(t.shape)}")
    if check_finite and not bool(torch.isfinite(torch.cat([t.detach().reshape(B, -1) for t in qc], 1)).all()):
        bad = [name for name in expected if not torch.isfinite(getattr(qc, name)).all()]
        raise ValueError(f"cost(theta).{bad[0]} is not finite")
    if check_weights:
        _check_weights(qc.stage_weight, qc.terminal_weight)
    return qc


def _check_weights(W: torch.Tensor, P: torch.Tensor | None = None) -> None:
    """The stage weight of (5a) must be symmetric positive definite in every row, the terminal weight symmetric
    (the gradients of the envelope statistics assume both symmetric)."""
    if not torch.allclose(W, W.mT, rtol=1e-10, atol=1e-12):
        raise ValueError("cost(theta).stage_weight must be symmetric")
    if P is not None and not torch.allclose(P, P.mT, rtol=1e-10, atol=1e-12):
        raise ValueError("cost(theta).terminal_weight must be symmetric")
    _, info = torch.linalg.cholesky_ex(W.detach())
    if bool((info != 0).any()):
        rows = torch.nonzero(info != 0).flatten().tolist()
        raise ValueError(f"stage weight M(theta) is not positive definite in batch rows {rows}")
