"""What both lockstep trainers keep the same way: their checkpointed state and the roll-back of a failed batch.

:class:`~torch_mpcrl.training.LockstepQLearning` and :class:`~torch_mpcrl.training.LockstepDPG`
hold the same per-agent state (theta, theta_tilde, theta_bar, the system's state, the agents'
random generators, the IDW data sets, the optimiser, the exploration history); these functions
save, restore and roll it back for either, so that a checkpoint and a failed batch mean the same
thing under both learners.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from torch_mpcrl.mpc import one_thread
from torch_mpcrl.training.qlearning import BatchLog, TrainingError

__all__ = ["trainer_state", "load_trainer_state", "run_or_roll_back"]

_TENSORS = ("theta", "theta_tilde", "theta_bar", "state", "exploration_cost", "previous_states")


def trainer_state(trainer: Any) -> dict[str, Any]:
    """Everything a lockstep trainer needs to continue exactly: parameters, state, RNGs, data sets,
    optimiser, history, and the device kind whose generators these are (the tensors are copies or
    are never changed in place)."""
    return {
        "theta": trainer.theta,
        "theta_tilde": trainer.theta_tilde.detach().clone(),
        "theta_bar": trainer.theta_bar,
        "state": trainer.state,
        "global_step": trainer.global_step,
        "batch": trainer.batch,
        "exploration_cost": trainer.exploration_cost,
        "previous_states": trainer.previous_states,
        "generators": [g.get_state() for g in trainer.generators],
        "datasets": {
            i: {k: v.clone() for k, v in ds.state_dict().items()}  # buffers change in place
            for i, ds in trainer.datasets.items()
        },
        "history": list(trainer.history),
        "agents": [dataclasses.asdict(a) for a in trainer.agents],
        "solver_stats": dict(trainer.mpc.solver_stats),
        "optim": trainer.optim.state_dict(),
        "device": trainer.theta.device.type,  # the random generators' kind: a run resumes on the same kind
    }


def load_trainer_state(trainer: Any, sd: dict[str, Any], learner: str) -> None:
    """Restore :func:`trainer_state` into ``trainer``; the learner, the agents and the device kind must match.

    Raises
    ------
    ValueError
        For a checkpoint of the other learner, of other agents or of another device kind.
    """
    saved_learner = sd.get("learner", "qlearning")  # Q-learning checkpoints carry no learner
    if saved_learner != learner:
        raise ValueError(f"the checkpoint is of a {saved_learner} trainer, not of a {learner} one")
    if sd["agents"] != [dataclasses.asdict(a) for a in trainer.agents]:
        raise ValueError("checkpoint agents differ from this trainer's agents")
    saved, device = sd.get("device", "cpu"), trainer.theta.device
    if saved != device.type:
        raise ValueError(
            f"the checkpoint was trained on {saved} and this trainer is on {device.type}: the agents' random "
            f"generators are {saved}'s, so the run resumes exactly only there (device={saved!r})"
        )
    for key in _TENSORS:
        setattr(trainer, key, sd[key].to(device, copy=True))
    trainer.global_step, trainer.batch = int(sd["global_step"]), int(sd["batch"])
    for g, st in zip(trainer.generators, sd["generators"]):
        g.set_state(st)
    for i, ds in trainer.datasets.items():
        ds.load_state_dict(sd["datasets"][i])
    trainer.history = list(sd["history"])
    trainer.mpc.solver_stats.update(sd["solver_stats"])
    if "optim" in sd:  # checkpoints of earlier versions have none
        trainer.optim.load_state_dict(sd["optim"])


def run_or_roll_back(trainer: Any, batch: Callable[[], BatchLog]) -> BatchLog:
    """``batch()`` on torch's one thread (small kernels: the thread pool only costs here); on a
    :class:`TrainingError` the trainer is put back at the batch start (parameters, state, optimiser,
    generators) and the error raised on."""
    snapshot = {k: getattr(trainer, k).clone() for k in ("theta", "theta_tilde", "theta_bar", "state")}
    optim = trainer.optim.state_dict()
    rng = [g.get_state() for g in trainer.generators]
    try:
        with one_thread():
            return batch()
    except TrainingError:
        for k, v in snapshot.items():
            setattr(trainer, k, v)
        trainer.optim.load_state_dict(optim)
        for g, st in zip(trainer.generators, rng):
            g.set_state(st)
        raise
