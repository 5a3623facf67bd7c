"""Q-learning's equations and records: the TD error (12)/(14), the p-step targets (26), a batch Gauss-Newton step.

The functions are the paper's formulas on batched tensors (a leading agent
dimension A); :class:`AgentSpec`, :class:`BatchLog` and :class:`TrainingError`
are what the lockstep trainer (:mod:`torch_mpcrl.training.lockstep`) takes,
returns and raises.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "AgentSpec",
    "BatchLog",
    "TrainingError",
    "td_error",
    "p_step_targets",
    "gauss_newton_step",
    "all_finite",
    "collect_targets",
    "check_trainer_options",
    "check_task_outputs",
    "failure",
    "UPDATES",
    "OPTIMIZERS",
]

UPDATES = ("step", "batch", "gauss-newton")
"""Values of ``LockstepQLearning(update=...)``."""
OPTIMIZERS = ("sgd", "momentum", "adam")
"""Named optimisers of ``LockstepQLearning(optimizer=...)``."""


class TrainingError(RuntimeError):
    """A batch could not be completed (an MPC solve failed, theta became non-finite, or the task's
    ``step``/``stage_cost`` gave a wrong shape or a non-finite value).

    The trainer is restored to the state it had at the start of that batch, so
    a checkpoint written after this error resumes there.

    Attributes
    ----------
    step : int
        Global step at which the failure happened.
    agents : list[str]
        Names of the agents concerned.
    run_dir : pathlib.Path or None
        The run folder, where :func:`torch_mpcrl.train` wrote the checkpoint of the batch start.
    repeats : bool
        Whether resuming would repeat the failure (a non-finite update, not a solver's).
    """

    def __init__(self, message: str, step: int, agents: list[str]) -> None:
        super().__init__(message)
        self.step, self.agents = step, agents
        self.run_dir: Path | None = None
        self.repeats = False


@dataclasses.dataclass(frozen=True)
class AgentSpec:
    """One learning agent: its explorer, noise level and seed (and, in a sweep, its open choices)."""

    explore: str
    seed: int
    sigma: float
    sweep: bool = False  #: part of a sigma sweep: the name carries sigma
    #: in a sweep of open choices, the agent's ((option, value), ...), e.g. (("saturation", "norm"),);
    #: they do not enter its seed, so the agents of one seed share their random draws across choices
    choices: tuple = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "choices", tuple((str(k), v) for k, v in self.choices))  # JSON lists -> tuples

    @property
    def name(self) -> str:
        """Run name, e.g. ``variance_seed0``, ``variance_sigma0.1_seed0`` (sigma sweep),
        ``variance_saturation-norm_seed0`` (sweep of an open choice)."""
        label = self.explore + "".join(f"_{k}-{v}" for k, v in self.choices)
        if self.sweep:
            return f"{label}_sigma{self.sigma:g}_seed{self.seed}"
        return f"{label}_seed{self.seed}"


@dataclasses.dataclass
class BatchLog:
    """What one batch produced, one row per agent (all tensors on CPU)."""

    batch: int  #: index of the batch
    global_step: int  #: steps done after the batch
    cost: torch.Tensor  #: (A,) summed stage cost of the batch
    update_norm: torch.Tensor  #: (A,) |theta_new - theta_old| at the boundary
    perturbation_norm: torch.Tensor  #: (A,) |theta_bar - theta|
    td_mean: torch.Tensor  #: (A,) mean TD error of the batch
    td_abs: torch.Tensor  #: (A,) mean |TD error|
    variance_mean: torch.Tensor  #: (A,) mean IDW variance (24) along the batch (nan if unused)
    variance_std: torch.Tensor  #: (A,) its standard deviation
    n_points: torch.Tensor  #: (A,) size of the IDW data set
    theta: torch.Tensor  #: (A, p) theta after the boundary
    state_mean: torch.Tensor  #: (A, n)
    action_mean: torch.Tensor  #: (A, m)
    seconds: float  #: wall time of the batch


def all_finite(t: torch.Tensor) -> bool:
    """``bool(torch.isfinite(t).all())``; in NumPy for a CPU tensor (a per-step check: ~2 us, not ~7)."""
    if t.device.type == "cpu" and t.dtype in (torch.float64, torch.float32):
        return bool(np.isfinite(t.detach().numpy()).all())
    return bool(torch.isfinite(t).all())


def td_error(cost: torch.Tensor, next_value: torch.Tensor, q_value: torch.Tensor, gamma: float) -> torch.Tensor:
    """TD error of (12) / (14): delta = L(s, a) + gamma V(s+) - Q(s, a), elementwise."""
    return cost + gamma * next_value - q_value


def p_step_targets(costs: torch.Tensor, values: torch.Tensor, gamma: float, p: int) -> torch.Tensor:
    """The p-step V-targets (26) of one batch, for every start that has p successors.

    Parameters
    ----------
    costs : torch.Tensor
        (A, b) stage costs L(s_j, a_j) of the batch.
    values : torch.Tensor
        (A, b) V_theta_bar(s_j) at the visited states.
    gamma : float
        Discount factor.
    p : int
        Steps before bootstrapping, 1 <= p < b.

    Returns
    -------
    torch.Tensor
        (A, b - p): entry i is V_t(s_i) = sum_{l<p} gamma^l L_{i+l} + gamma^p V(s_{i+p}).
    """
    b = costs.shape[1]
    if not 1 <= p < b:
        raise ValueError(f"p must satisfy 1 <= p < batch length {b}; got {p}")
    disc = gamma ** torch.arange(p, dtype=costs.dtype, device=costs.device)
    windows = costs[:, : b - 1].unfold(1, p, 1)  # (A, b - p, p), window i = L_i .. L_{i+p-1}
    return windows @ disc + gamma**p * values[:, p:]


def gauss_newton_step(grads: torch.Tensor, deltas: torch.Tensor, regularisation: float = 1e-6) -> torch.Tensor:
    """The Gauss-Newton (least-squares) direction of a batch, (sum g g' + lambda I)^-1 sum delta g.

    With ``update="gauss-newton"`` the trainer sets theta_tilde = theta + alpha d
    at the batch boundary, d this direction: the regularised least-squares fit
    of the TD errors by the Q gradients (what mpcrl calls second-order LSTD
    Q-learning with an approximate Hessian). The paper prints only the
    first-order (14).

    Parameters
    ----------
    grads : torch.Tensor
        (A, b, p) g_k = grad_theta Q_theta(s_k, a_k) of each step of the batch.
    deltas : torch.Tensor
        (A, b) TD errors delta_k.
    regularisation : float
        Relative Tikhonov term: lambda = regularisation * trace(sum g g') / p per
        row (a fraction of the mean eigenvalue), so it does not depend on the
        scale of Q. A row whose lambda is 0 gets the minimum-norm solution.

    Returns
    -------
    torch.Tensor
        (A, p) directions d.
    """
    if grads.dim() != 3 or deltas.shape != grads.shape[:2]:
        raise ValueError(f"grads must be (A, b, p) and deltas (A, b); got {tuple(grads.shape)}, {tuple(deltas.shape)}")
    p = grads.shape[-1]
    h = grads.transpose(1, 2) @ grads  # (A, p, p)
    rhs = (deltas[:, :, None] * grads).sum(1)  # (A, p)
    lam = regularisation * h.diagonal(dim1=1, dim2=2).sum(1) / p
    h = h + lam[:, None, None] * torch.eye(p, dtype=h.dtype, device=h.device)
    driver = "gelsd" if h.device.type == "cpu" else None
    return torch.linalg.lstsq(h, rhs[:, :, None], driver=driver).solution[:, :, 0]


def collect_targets(
    datasets: dict,
    theta_bar: torch.Tensor,
    states: torch.Tensor,
    costs: torch.Tensor,
    values: torch.Tensor,
    gamma: float,
    p: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Algorithm 1, lines 10-14: each variance agent's IDW variance (24) along its batch, then the batch's
    p-step V-targets (26) at eta = [theta_bar; s_j] into its data set D (rule (27) keeps M_max points).

    Parameters
    ----------
    datasets : dict
        Agent row -> :class:`~torch_mpcrl.IDWVariance`.
    theta_bar : torch.Tensor
        (A, p) the batch's perturbed parameters.
    states, costs, values : torch.Tensor
        (A, b, n), (A, b), (A, b): the batch's states, stage costs and V_theta_bar(s_j).
    gamma : float
        Discount factor.
    p : int
        Steps of the targets (26).

    Returns
    -------
    tuple of torch.Tensor
        (A,) mean and standard deviation of r^2 along the batch (nan where unused or D is empty), and the
        (A,) sizes of the data sets after the batch (0 where unused).
    """
    A, b = costs.shape
    nan = torch.full((A,), math.nan, dtype=costs.dtype)
    var_mean, var_std, n_points = nan.clone(), nan.clone(), torch.zeros(A, dtype=torch.long)
    if not datasets:
        return var_mean, var_std, n_points
    targets = p_step_targets(costs, values, gamma, p)
    for i, ds in datasets.items():
        eta = torch.cat([theta_bar[i].expand(b, -1), states[i]], dim=1)
        if ds.n_points:
            with torch.no_grad():
                r2 = ds(eta, values[i])
            var_mean[i], var_std[i] = r2.mean(), r2.std()
        ds.add(eta[: b - p], targets[i])
        n_points[i] = ds.n_points
    return var_mean, var_std, n_points


_CHOICES = {
    "update": UPDATES,
    "variance_states": ("batch_start", "previous_batch"),
    "noise_scale": ("absolute", "normalised"),
    "saturation": ("componentwise", "norm", "max"),
}


def check_trainer_options(
    agents: Sequence[AgentSpec],
    batch_length: int,
    p: int,
    *,
    update: str,
    variance_states: str,
    noise_scale: str,
    saturation: str,
    optimizer: Any,
    lr_scheduler: Any,
    gn_regularisation: float,
) -> None:
    """What ``LockstepQLearning`` refuses (it is also built directly, without :class:`TrainOptions`).

    Raises
    ------
    ValueError, TypeError
        For no agents, p outside [1, b), an unknown choice, or a bad optimiser, scheduler or regulariser.
    """
    if not agents:
        raise ValueError("agents must not be empty")
    if not 1 <= p < batch_length:
        raise ValueError(f"p must satisfy 1 <= p < batch_length ({batch_length}); got {p}")
    for name, value in dict(
        update=update, variance_states=variance_states, noise_scale=noise_scale, saturation=saturation
    ).items():
        if value not in _CHOICES[name]:
            raise ValueError(f"{name} must be one of {_CHOICES[name]}; got {value!r}")
    if not (callable(optimizer) or optimizer in OPTIMIZERS):
        raise ValueError(f"optimizer must be one of {OPTIMIZERS} or a callable; got {optimizer!r}")
    if lr_scheduler is not None and not callable(lr_scheduler):
        raise TypeError(f"lr_scheduler must be None or a callable optimizer -> scheduler; got {lr_scheduler!r}")
    if not (math.isfinite(gn_regularisation) and gn_regularisation >= 0):
        raise ValueError(f"gn_regularisation must be finite and >= 0; got {gn_regularisation}")


def failure(
    agents: Sequence[AgentSpec], err: Exception | None, rows: list[int], s: torch.Tensor, step: int, batch: int
) -> TrainingError:
    """The :class:`TrainingError` of a failed MPC solve (``err``) or, without one, a non-finite theta update,
    naming the agents of ``rows`` (modulo the number of agents) and their states."""
    A = len(agents)
    idx = sorted({r % A for r in rows})
    names = [agents[i].name for i in idx]
    states = "; ".join(f"{agents[i].name}: s = {s[i].tolist()}" for i in idx)
    what = f"MPC solve failed ({err})" if err is not None else "non-finite theta update"
    return TrainingError(f"step {step} (batch {batch}): {what} for {names}; states: {states}", step, names)


def check_task_outputs(
    task: Any, agents: Sequence[AgentSpec], s: torch.Tensor, s_next: Any, cost: Any, step: int, batch: int
) -> None:
    """The task's ``step()`` and ``stage_cost()`` gave an (A, n) state and (A,) costs, all finite (one cheap
    check per step); otherwise a :class:`TrainingError` naming the task, the step and the bad value."""
    try:  # the cheap check of every step (~3 us a tensor in NumPy); the slow one below says what is wrong
        if s_next.shape == s.shape and cost.shape == s.shape[:1] and all_finite(s_next) and all_finite(cost):
            return
    except (AttributeError, TypeError, RuntimeError):  # not a tensor, or no NumPy view of it
        pass
    for what, value, shape in (("step(s, a)", s_next, tuple(s.shape)), ("stage_cost(s, a)", cost, (s.shape[0],))):
        if not isinstance(value, torch.Tensor):
            problem = f"returned a {type(value).__name__}, not a tensor of shape {shape}"
        elif tuple(value.shape) != shape:
            problem = f"returned shape {tuple(value.shape)}, expected {shape}"
        elif not all_finite(value):
            rows = torch.nonzero(~torch.isfinite(value.reshape(shape[0], -1)).all(1)).flatten().tolist()
            i = rows[0]
            problem = (
                f"returned a non-finite value for {[agents[r].name for r in rows]}: "
                f"{value[i].tolist()} at s = {s[i].tolist()}"
            )
        else:
            continue
        name = getattr(task, "name", type(task).__name__)
        err = ValueError(f"task {name!r}: {what} {problem}")
        raise TrainingError(f"step {step} (batch {batch}): {err}", step, [a.name for a in agents]) from err
