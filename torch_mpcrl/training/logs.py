"""TensorBoard for a run: each agent's scalars of a batch, and the trajectory figures (Figs. 3 and 5).

Tags (x-axis: global step): ``cost/batch``, ``cost/stage_mean`` (the batch cost over its
steps), ``params/update_norm``, ``explore/perturbation_norm``, ``losses/td_error``,
``losses/td_abs``, ``idw/variance_mean``, ``idw/variance_std``, ``idw/n_points``,
``theta/<name>``, ``rollout/state_<j>_mean``, ``rollout/action_<j>_mean``,
``charts/SPS``, ``solver/retries``, ``solver/failures``; at the end ``eval/*``,
``hparam/*`` and ``figures/*``.
"""

from __future__ import annotations

import math
from typing import Any

from torch_mpcrl.training.results import run_figures

__all__ = ["log_batch", "figures"]


def log_batch(writers: dict, trainer: Any, log, sps: float) -> None:
    """TensorBoard scalars of one batch, one sub-run per agent (x-axis: global_step).

    Each agent's scalars go into one event (one Summary with a value per tag, what
    ``add_scalar`` writes one at a time): 80 agents x 33 scalars cost ~0.3 s per batch
    through ``add_scalar``, which was 15 % of a batch of the 80-agent protocol.
    """
    from tensorboard.compat.proto.summary_pb2 import Summary

    step, b = log.global_step, trainer.b
    names = trainer.mpc.theta_names
    cols = {
        k: getattr(log, k).tolist()
        for k in (
            "cost",
            "update_norm",
            "perturbation_norm",
            "td_mean",
            "td_abs",
            "variance_mean",
            "variance_std",
            "n_points",
            "theta",
            "state_mean",
            "action_mean",
        )
    }
    stats = trainer.mpc.solver_stats
    for i, agent in enumerate(trainer.agents):
        c = {k: v[i] for k, v in cols.items()}
        values = [
            ("cost/batch", c["cost"]),
            ("cost/stage_mean", c["cost"] / b),
            ("params/update_norm", c["update_norm"]),
            ("explore/perturbation_norm", c["perturbation_norm"]),
            ("losses/td_error", c["td_mean"]),
            ("losses/td_abs", c["td_abs"]),
        ]
        if i in trainer.datasets:
            if not math.isnan(c["variance_mean"]):
                values += [("idw/variance_mean", c["variance_mean"]), ("idw/variance_std", c["variance_std"])]
            values.append(("idw/n_points", int(c["n_points"])))
        values += [(f"theta/{name}", c["theta"][j]) for j, name in enumerate(names)]
        values += [(f"rollout/state_{j}_mean", x) for j, x in enumerate(c["state_mean"])]
        values += [(f"rollout/action_{j}_mean", x) for j, x in enumerate(c["action_mean"])]
        values += [("charts/SPS", sps), ("solver/retries", stats["retries"]), ("solver/failures", stats["failures"])]
        summary = Summary(value=[Summary.Value(tag=tag, simple_value=float(x)) for tag, x in values])
        writers[agent.name]._get_file_writer().add_summary(summary, step)


def figures(run_dir, writers, trainer, task, explo_s, explo_a, ex_states, ex_actions) -> None:
    """Figs. 3/5 of a local run (:func:`~torch_mpcrl.training.results.run_figures`), also in TensorBoard."""
    records = [{"explore": a.explore, "sigma": a.sigma} for a in trainer.agents]
    traj = {
        "exploration_states": explo_s.numpy(),
        "exploration_actions": explo_a.numpy(),
        "exploitation_states": ex_states.numpy(),
        "exploitation_actions": ex_actions.numpy(),
    }
    first = writers[trainer.agents[0].name]
    for tag, fig in run_figures(run_dir, task, records, traj).items():
        first.add_figure(f"figures/{tag}", fig, trainer.global_step)
