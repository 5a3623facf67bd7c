"""The exploration schemes of the paper, one small class each.

Every explorer has the same two methods, called by the trainer on the rows
(agents) that use it:

* ``perturb(theta, state, generators, step)`` at each batch start turns the
  policy parameters theta into the exploration parameters theta_bar (identity
  for the action-space schemes);
* ``act(action, generators)`` at every step perturbs the greedy action
  (identity for the parameter-space schemes).

Each agent owns a ``torch.Generator``, so an agent's noise does not depend on
which other agents run beside it.

====================  ==========================================================  ===========
name                  scheme                                                      paper
====================  ==========================================================  ===========
``none``              greedy, no exploration                                      -
``action``            a = pi_theta(s) + zeta_a, clipped to the action bounds      (15)
``param``             theta_bar = theta + zeta_p, greedy in Q_theta_bar           (16)-(17)
``variance``          theta_bar = theta + beta (sat(grad r^2, +-2 sigma) + zeta/2)  (29)-(31)
``variance-nograd``   theta_bar = theta + beta zeta_p / 2 (ablation: no gradient)  -
``variance-randdir``  the gradient term replaced by a uniformly random direction    -
                      of the same saturated length (ablation: direction control)
====================  ==========================================================  ===========

The saturation sat of (30) has three readings (``saturation=``, see
:func:`saturate`): componentwise (literal), by the Euclidean norm, by the max-norm.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Literal, Protocol

import torch

from torch_mpcrl.idw import IDWVariance

__all__ = [
    "Explorer",
    "NoExploration",
    "ActionNoise",
    "ParameterNoise",
    "VarianceExploration",
    "SATURATIONS",
    "saturate",
    "EXPLORERS",
    "make_explorer",
    "gaussian",
    "gaussian_steps",
]


class Explorer(Protocol):
    """What the trainer needs of an exploration scheme."""

    name: str
    sigma: float

    def perturb(
        self, theta: torch.Tensor, state: torch.Tensor, generators: Sequence[torch.Generator], step: int
    ) -> torch.Tensor:
        """theta (A, p) -> theta_bar (A, p) at a batch start."""
        ...

    def act(self, action: torch.Tensor, generators: Sequence[torch.Generator]) -> torch.Tensor:
        """Greedy action (A, m) -> applied action (A, m) at every step."""
        ...


def gaussian(shape: tuple[int, ...], generators: Sequence[torch.Generator], like: torch.Tensor) -> torch.Tensor:
    """One standard-normal row per agent, each from the agent's own generator."""
    rows = [torch.randn(shape, generator=g, dtype=like.dtype, device=g.device) for g in generators]
    return torch.stack(rows).to(like.device)


def gaussian_steps(
    steps: int, shape: tuple[int, ...], generators: Sequence[torch.Generator], like: torch.Tensor
) -> torch.Tensor:
    """The rows of ``steps`` successive :func:`gaussian` calls at once, (A, steps, *shape).

    Equal to the bit to drawing them step by step: torch draws fewer than 16 normals
    from a CPU generator one after another, so chunks of fewer than 16 numbers give
    the same stream (tests/test_explore.py checks it) and leave each generator where
    the step-by-step draws would.
    """
    per = max(1, math.prod(shape))
    out = []
    for g in generators:
        chunk = max(1, 15 // per) if g.device.type == "cpu" else 1
        parts = [
            torch.randn((min(chunk, steps - i), *shape), generator=g, dtype=like.dtype, device=g.device)
            for i in range(0, steps, chunk)
        ]
        out.append(torch.cat(parts))
    return torch.stack(out).to(like.device)


class NoExploration:
    """Greedy policy: theta_bar = theta and a = pi_theta(s)."""

    name = "none"

    def __init__(self, sigma: float = 0.0) -> None:
        self.sigma = float(sigma)

    def perturb(self, theta, state, generators, step):  # noqa: D102
        return theta.clone()

    def act(self, action, generators):  # noqa: D102
        return action


class ActionNoise(NoExploration):
    """Gaussian action noise (15): a = pi_theta(s) + zeta_a, zeta_a ~ N(0, sigma_a^2 I).

    Parameters
    ----------
    sigma : float
        Standard deviation sigma_a of the action noise.
    low, high : torch.Tensor, optional
        Action bounds (m,); the perturbed action is clipped to them.
    """

    name = "action"

    def __init__(self, sigma: float, low: torch.Tensor | None = None, high: torch.Tensor | None = None) -> None:
        if not sigma >= 0:
            raise ValueError(f"sigma must be >= 0; got {sigma}")
        self.sigma = float(sigma)
        self.low, self.high = low, high

    def act(self, action, generators, noise=None):
        """Greedy action (A, m) -> noisy action; ``noise`` (A, m): standard normals drawn ahead
        (:func:`gaussian_steps`), else drawn here from ``generators``."""
        noisy = action + self.sigma * (gaussian(action.shape[1:], generators, action) if noise is None else noise)
        if self.low is not None:
            noisy = torch.maximum(noisy, self.low.to(noisy))
        if self.high is not None:
            noisy = torch.minimum(noisy, self.high.to(noisy))
        return noisy


class ParameterNoise(NoExploration):
    """Gaussian parameter noise (16): theta_bar = theta + zeta_p, zeta_p ~ N(0, sigma_p^2 I).

    The exploration policy is greedy w.r.t. Q_theta_bar (17); the trainer takes
    care of that by solving the MPC at theta_bar.

    Parameters
    ----------
    sigma : float
        Standard deviation sigma_p.
    scale : torch.Tensor, optional
        Per-parameter scale (p,): the noise is sigma * scale * N(0, I). Pass
        half the width of the parameter bounds to perturb normalised parameters
        (section III); default 1 (absolute).
    """

    name = "param"

    def __init__(self, sigma: float, scale: torch.Tensor | None = None) -> None:
        if not sigma >= 0:
            raise ValueError(f"sigma must be >= 0; got {sigma}")
        self.sigma = float(sigma)
        self.scale = scale

    def _noise(self, theta, generators) -> torch.Tensor:
        zeta = self.sigma * gaussian(theta.shape[1:], generators, theta)
        return zeta if self.scale is None else zeta * self.scale.to(theta)

    def perturb(self, theta, state, generators, step):  # noqa: D102
        return theta + self._noise(theta, generators)


SATURATIONS = ("componentwise", "norm", "max")
"""Readings of the bound sat(., -2 sigma_p, 2 sigma_p) of (30), see :func:`saturate`."""


def saturate(
    grad: torch.Tensor, bound: float, saturation: str = "componentwise", scale: torch.Tensor | None = None
) -> torch.Tensor:
    """The saturation of (30), ``sat(grad, -bound, bound)``, row by row, in one of three readings.

    Parameters
    ----------
    grad : torch.Tensor
        (A, p), one gradient per row.
    bound : float
        The bound, 2 sigma_p in (30).
    saturation : {"componentwise", "norm", "max"}
        ``"componentwise"`` clamps every component to [-bound, bound] (the literal
        reading of sat); ``"norm"`` scales the row to Euclidean length <= bound,
        grad min(1, bound / |grad|); ``"max"`` scales the row so that its largest
        component is <= bound, grad min(1, bound / max_i |grad_i|). The last two
        keep the gradient's direction.
    scale : torch.Tensor, optional
        (p,) per-parameter scale of the noise (``noise_scale="normalised"``). The
        bound then holds in the noise's coordinates: grad / scale is saturated and
        multiplied back by scale, so componentwise reads |grad_i| <= bound scale_i
        and norm/max bound |grad / scale| or max_i |grad_i / scale_i|.

    Returns
    -------
    torch.Tensor
        (A, p) saturated gradient.
    """
    if saturation not in SATURATIONS:
        raise ValueError(f"saturation must be one of {SATURATIONS}; got {saturation!r}")
    u = grad if scale is None else grad / scale.to(grad)
    if saturation == "componentwise":
        u = u.clamp(-bound, bound)
    else:
        size = u.norm(dim=-1, keepdim=True) if saturation == "norm" else u.abs().amax(dim=-1, keepdim=True)
        factor = torch.where(size > bound, bound / size.clamp_min(torch.finfo(u.dtype).tiny), 1.0)
        u = u * factor
    return u if scale is None else u * scale.to(grad)


class VarianceExploration(ParameterNoise):
    """Variance-based perturbation in parameter space, (29)-(31).

    theta_bar = theta + beta_k (sat(grad_theta r^2(theta, s), -2 sigma_p, 2 sigma_p) + zeta_p / 2)

    with r^2 the IDW variance (24) of V_theta(s) at eta = (theta, s) against
    each agent's data set, its gradient (28) by autograd through the IDW module
    and the MPC's exact value gradient, and the GLIE decay beta_k = beta_a exp(-omega k)
    (section V-B; beta_a = 1, omega = 0 give (29) as printed).

    Parameters
    ----------
    sigma : float
        sigma_p of (29)-(30).
    value : callable
        ``value(state (A, n), theta (A, p)) -> (A,)``, V_theta(s), differentiable
        in theta (e.g. ``mpc.value``).
    datasets : sequence of IDWVariance
        One data set per agent that uses this explorer, in row order.
    scale : torch.Tensor, optional
        Per-parameter noise scale (p,), as for :class:`ParameterNoise`; the bound
        of (30) then holds in the scaled coordinates (see :func:`saturate`).
    beta_a, omega : float
        GLIE decay of the whole perturbation.
    use_gradient : bool
        False gives the ablation theta + beta zeta_p / 2 (no gradient term).
    saturation : {"componentwise", "norm", "max"}
        Reading of the bound of (30), see :func:`saturate`.
    direction : {"gradient", "random"}
        ``"random"`` is the direction-control ablation ``variance-randdir``: the
        saturated gradient is computed as for ``variance`` and replaced by a
        uniformly random unit direction (drawn from the agent's generator, before
        the noise) times the saturated gradient's length; with a noise ``scale``
        direction and length are taken in the scaled coordinates.

    Attributes
    ----------
    last_gradient : torch.Tensor or None
        The gradient term (A, p) of the last ``perturb`` call (saturated gradient,
        or its random-direction replacement).
    """

    name = "variance"

    def __init__(
        self,
        sigma: float,
        value: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        datasets: Sequence[IDWVariance],
        scale: torch.Tensor | None = None,
        beta_a: float = 1.0,
        omega: float = 0.0,
        use_gradient: bool = True,
        saturation: str = "componentwise",
        direction: str = "gradient",
    ) -> None:
        super().__init__(sigma, scale)
        if omega < 0:
            raise ValueError(f"omega must be >= 0; got {omega}")
        if saturation not in SATURATIONS:
            raise ValueError(f"saturation must be one of {SATURATIONS}; got {saturation!r}")
        if direction not in ("gradient", "random"):
            raise ValueError(f"direction must be 'gradient' or 'random'; got {direction!r}")
        self.value = value
        self.datasets = list(datasets)
        self.beta_a, self.omega = float(beta_a), float(omega)
        self.use_gradient = bool(use_gradient)
        self.saturation, self.direction = saturation, direction
        if not use_gradient:
            self.name = "variance-nograd"
        else:
            self.name = "variance" if direction == "gradient" else "variance-randdir"
        self.last_gradient: torch.Tensor | None = None

    def variance_gradient(self, theta: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """grad_theta r^2(eta) of (28) at eta = (theta, s), one row per agent, (A, p).

        ``state`` is (A, n), or (A, K, n) to average r^2 over K states per agent
        (one batched MPC call for all of them). Rows whose data set is still
        empty get a zero gradient.
        """
        states = state[:, None, :] if state.dim() == 2 else state
        A, K, n = states.shape
        theta = theta.detach().requires_grad_(True)
        with torch.enable_grad():
            rows = theta[:, None, :].expand(A, K, -1)
            v_hat = self.value(states.reshape(A * K, n), rows.reshape(A * K, -1)).reshape(A, K)
            r2 = [
                ds(torch.cat([rows[i], states[i]], dim=1), v_hat[i]).mean()
                for i, ds in enumerate(self.datasets)
                if ds.n_points
            ]
            if not r2:
                return torch.zeros_like(theta.detach())
            (grad,) = torch.autograd.grad(torch.stack(r2).sum(), theta)
        return grad

    def gradient_term(
        self, theta: torch.Tensor, state: torch.Tensor, generators: Sequence[torch.Generator]
    ) -> torch.Tensor:
        """The first term of (29): sat(grad r^2) of (30), or its random-direction replacement."""
        if not self.use_gradient:
            return torch.zeros_like(theta)
        scale = None if self.scale is None else self.scale.to(theta)
        grad = saturate(self.variance_gradient(theta, state), 2.0 * self.sigma, self.saturation, scale)  # (30)
        if self.direction == "gradient":
            return grad
        length = (grad if scale is None else grad / scale).norm(dim=1, keepdim=True)
        z = gaussian(theta.shape[1:], generators, theta)
        unit = z / z.norm(dim=1, keepdim=True)  # uniform on the sphere
        return length * (unit if scale is None else unit * scale)

    def perturb(self, theta, state, generators, step):  # noqa: D102
        beta = self.beta_a * math.exp(-self.omega * step)
        grad = self.gradient_term(theta, state, generators)
        self.last_gradient = grad
        return theta + beta * (grad + 0.5 * self._noise(theta, generators))  # (29)


EXPLORERS: dict[str, type] = {
    "none": NoExploration,
    "action": ActionNoise,
    "param": ParameterNoise,
    "variance": VarianceExploration,
    "variance-nograd": VarianceExploration,
    "variance-randdir": VarianceExploration,
}
"""Explorer name -> class. ``variance-nograd`` is ``VarianceExploration(use_gradient=False)``,
``variance-randdir`` is ``VarianceExploration(direction="random")``."""


def make_explorer(
    name: str,
    sigma: float,
    *,
    action_low=None,
    action_high=None,
    scale=None,
    value=None,
    datasets=(),
    beta_a: float = 1.0,
    omega: float = 0.0,
    saturation: Literal["componentwise", "norm", "max"] = "componentwise",
) -> Explorer:
    """Build the explorer ``name`` of :data:`EXPLORERS` with its noise level ``sigma``.

    ``saturation`` is the reading of the bound (30) for the variance explorers
    (see :func:`saturate`); the other explorers ignore it.
    """
    if saturation not in SATURATIONS:
        raise ValueError(f"saturation must be one of {SATURATIONS}; got {saturation!r}")
    if name not in EXPLORERS:
        raise ValueError(f"unknown explorer {name!r}; choose from {sorted(EXPLORERS)}")
    if name == "none":
        return NoExploration(sigma)
    if name == "action":
        return ActionNoise(sigma, action_low, action_high)
    if name == "param":
        return ParameterNoise(sigma, scale)
    return VarianceExploration(
        sigma,
        value,
        datasets,
        scale,
        beta_a,
        omega,
        use_gradient=(name != "variance-nograd"),
        saturation=saturation,
        direction="random" if name == "variance-randdir" else "gradient",
    )
