"""The agents of a run: who they are (explorer, sigma, seed), their generators, explorers and IDW data sets.

Each agent draws every random number from its own ``torch.Generator``, seeded
from its explorer, seed and (in a sigma sweep) sigma only, so its result does
not depend on which agents run beside it (one process, Ray groups or alone).
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Sequence
from typing import Any, Literal

import torch

from torch_mpcrl.explore import make_explorer
from torch_mpcrl.idw import IDWVariance
from torch_mpcrl.training.options import TrainOptions, explorer_names
from torch_mpcrl.training.qlearning import AgentSpec

__all__ = ["agent_specs", "agent_seed", "explorer_groups", "perturb"]


def agent_specs(task: Any, options: TrainOptions) -> list[AgentSpec]:
    """The agents of a run: for each combination of the options' sweep (if any), each explorer, each
    sigma (the task's default if None), ``options.seeds`` seeds, in that order."""
    sigmas = options.sigma
    d = task.defaults
    agents = []
    for choices in options.combinations():
        for name in explorer_names(options.explore):
            default = d.action_noise_std if name == "action" else (0.0 if name == "none" else d.parameter_noise_std)
            for s in sigmas or [default]:
                agents += [
                    AgentSpec(name, options.seed + i, float(s), sweep=bool(sigmas and len(sigmas) > 1), choices=choices)
                    for i in range(options.seeds)
                ]
    return agents


def agent_seed(spec: AgentSpec) -> int:
    """A seed that depends only on the agent (its explorer and seed), not on its neighbours."""
    key = f"{spec.explore}/{spec.seed}" + (f"/{spec.sigma!r}" if spec.sweep else "")
    return zlib.crc32(key.encode()) ^ (spec.seed * 0x9E3779B1 & 0xFFFFFFFF)


def explorer_groups(
    task: Any,
    agents: Sequence[AgentSpec],
    value: Callable,
    *,
    weighting: Literal["exp", "inverse"],
    max_samples: int,
    noise_scale: str,
    beta_a: float,
    omega: float,
    saturation: Literal["componentwise", "norm", "max"],
) -> tuple[dict[tuple[str, float], tuple[Any, torch.Tensor]], dict[int, IDWVariance]]:
    """One explorer per (explorer, sigma) group of agents, and an IDW data set (18)-(27) per variance agent.

    Returns
    -------
    groups : dict
        ``(name, sigma) -> (explorer, rows)``, rows a long tensor of the group's agents.
    datasets : dict
        Agent row -> its :class:`~torch_mpcrl.IDWVariance` over eta = [theta_bar; s] (variance agents only).
    """
    theta0 = task.mpc.theta.detach()
    dtype, device = theta0.dtype, theta0.device
    low, high = task.theta_bounds()
    s_low, s_high = task.state_bounds()
    scale = None if noise_scale == "absolute" else ((high - low) / 2).to(theta0)
    groups: dict[tuple[str, float], tuple[Any, torch.Tensor]] = {}
    datasets: dict[int, IDWVariance] = {}
    for name, sigma in dict.fromkeys((a.explore, a.sigma) for a in agents):
        rows = [i for i, a in enumerate(agents) if (a.explore, a.sigma) == (name, sigma)]
        own = []
        if name.startswith("variance"):
            for i in rows:
                datasets[i] = IDWVariance(
                    torch.cat([low, s_low]),
                    torch.cat([high, s_high]),
                    weighting=weighting,
                    max_samples=max_samples,
                    dtype=dtype,
                    device=device,
                )
                own.append(datasets[i])
        explorer = make_explorer(
            name,
            sigma,
            action_low=task.action_low.to(theta0),
            action_high=task.action_high.to(theta0),
            scale=scale,
            value=value,
            datasets=own,
            beta_a=beta_a,
            omega=omega,
            saturation=saturation,
        )
        groups[(name, sigma)] = (explorer, torch.tensor(rows, dtype=torch.long, device=device))
    return groups, datasets


def perturb(
    groups: dict, generators: Sequence[torch.Generator], theta: torch.Tensor, where: torch.Tensor, step: int
) -> torch.Tensor:
    """Algorithm 1, lines 6-7: theta_bar, each group's rows of theta perturbed by its explorer ((16), (29)-(30);
    the identity for action noise) at the states ``where`` (the batch start, or the previous batch's states),
    each agent drawing from its own generator."""
    theta_bar = theta.clone()
    for explorer, rows in groups.values():
        gens = [generators[i] for i in rows.tolist()]
        theta_bar[rows] = explorer.perturb(theta[rows], where[rows], gens, step)
    return theta_bar
