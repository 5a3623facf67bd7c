"""Algorithm 1 as one library call: :func:`train`, with TensorBoard logs, checkpoints and results.json.

``train(task, explore="variance", seeds=1, ...)`` runs every (explorer, sigma,
seed) agent in lockstep (:class:`~torch_mpcrl.training.LockstepQLearning`, one
batched MPC call per step for all of them) on any :class:`~torch_mpcrl.Task`
and writes the run folder ``<logdir>/<task.name>-<explore>-<time>/`` (see
:mod:`torch_mpcrl.training.run_folder`). Its options are the fields of
:class:`~torch_mpcrl.training.TrainOptions`; the run itself is
:func:`torch_mpcrl.training.loop.run_local` (or, with ``ray``, lockstep groups
as Ray Tune trials, :mod:`torch_mpcrl.training.cluster`).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from torch_mpcrl.task import check_task
from torch_mpcrl.training.cluster import is_cluster_run, train_on_ray
from torch_mpcrl.training.loop import run_context, run_local
from torch_mpcrl.training.options import TrainOptions
from torch_mpcrl.training.qlearning import AgentSpec, BatchLog
from torch_mpcrl.training.results import TrainResult

__all__ = ["train", "run_config_of"]


def train(
    task: Any,
    options: TrainOptions | None = None,
    *,
    resume: str | os.PathLike | None = None,
    trainer_options: Mapping[str, Any] | None = None,
    run_config: Mapping[str, Any] | None = None,
    on_batch: Callable[[Any, BatchLog, Path], None] | None = None,
    agents: Sequence[AgentSpec] | None = None,
    **overrides: Any,
) -> TrainResult:
    """Train MPC-based Q-learning agents on a task with the paper's explorers (Algorithm 1).

    Parameters
    ----------
    task : Task
        The system, its stage cost and its MPC (checked with :func:`~torch_mpcrl.check_task`).
    options : TrainOptions, optional
        The run's options (default ``TrainOptions()``: the variance explorer, one seed, the
        task's defaults for everything the task sets).
    **overrides
        Fields of :class:`~torch_mpcrl.training.TrainOptions` by name, replacing those of
        ``options``: ``train(task, explore="all", seeds=5, batches=10, logdir="runs")``.
        Every field is documented there (``explore``, ``seeds``, ``seed``, ``sigma``,
        ``batches``, ``alpha``, ``p``, ``max_samples``, ``update``, ``noise_scale``,
        ``weighting``, ``variance_states``, ``beta_a``, ``omega``, ``saturation``,
        ``optimizer``, ``project_bounds``, ``gn_regularisation``, ``exploitation_steps``,
        ``save_every``, ``sweep``, ``logdir``, ``progress``, ``ray``, ``agents_per_worker``).
    resume : path, optional
        Continue this run folder from its newest checkpoint; the task and the options
        must be the run's own (checked against its ``config.json``). A run that had
        finished is left as it is (``already_finished``).
    trainer_options : mapping, optional
        Further keyword arguments of :class:`~torch_mpcrl.training.LockstepQLearning` (or, with
        ``learner="dpg"``, of :class:`~torch_mpcrl.training.LockstepDPG`, e.g. its value ``features``)
        passed as they are, e.g. ``{"lr_scheduler": lambda opt:
        torch.optim.lr_scheduler.StepLR(opt, 5)}`` (``config.json`` records a callable by
        its name).
    run_config : mapping, optional
        What ``config.json`` records (default :func:`run_config_of`); the CLI adds the
        task's name and options so that ``--resume`` can rebuild the task. JSON values.
    on_batch : callable, optional
        ``on_batch(trainer, log, run_dir)`` after every batch, once its scalars and (on a
        checkpoint batch) its checkpoint are written: for reporting elsewhere (e.g. Ray
        Tune). ``log`` is the batch's :class:`~torch_mpcrl.training.BatchLog`.
    agents : sequence of AgentSpec, optional
        Train exactly these agents (e.g. one lockstep group of a Ray run) instead of every
        explorer x sigma x seed; the options still name the run and its checks.

    Returns
    -------
    TrainResult
        The per-agent records of ``results.json``, the run folder and the trainer.

    Raises
    ------
    TypeError
        For a task that is not a :class:`~torch_mpcrl.Task`, or an override that is no option.
    OptionsError
        For bad options (every problem in one message; a ``ValueError``), or a run that does
        not fit in memory.
    RunFolderError
        When ``resume`` names no run, an unreadable or foreign checkpoint, or a folder this
        process cannot write.
    TrainingError
        When a batch fails (an MPC solve, a non-finite update, or a task's ``step`` or
        ``stage_cost`` of a wrong shape or non-finite); the trainer is back at the
        batch start and a checkpoint of that state is written. ``err.run_dir`` is the run
        folder; ``err.repeats`` is True when resuming would repeat the same failure.
    Interrupted
        On Ctrl-C (SIGINT): during training the batch under way is finished and a checkpoint
        written; during the exploitation run the training's results are already in
        ``results.json`` and ``resume`` finishes the run.

    Notes
    -----
    Python's, numpy's and torch's global generators are seeded with ``seed`` and torch's
    default dtype is float64 during the call (restored after); every random draw of
    training comes from the agents' own generators, so an agent's result does not depend
    on the agents beside it. A task with episode state of its own (``reset_run()``, e.g.
    :func:`~torch_mpcrl.envs.from_gymnasium`'s reset counter) is reset at the start of a
    new run, so the same call twice gives the same result.

    Examples
    --------
    >>> import torch_mpcrl
    >>> task = torch_mpcrl.envs.make("lqr")
    >>> result = torch_mpcrl.train(task, explore="all", seeds=2, batches=2, progress=False,
    ...                            logdir=tmp)  # doctest: +SKIP
    """
    check_task(task)
    if options is None:
        options = TrainOptions(**overrides)
    elif overrides:
        options = dataclasses.replace(options, **overrides)
    on_ray = options.ray is not None or (resume is not None and is_cluster_run(resume))
    if on_ray and options.ray is None:  # a Ray run folder resumes on Ray (a local Ray when no address is given)
        options = dataclasses.replace(options, ray="")
    options.check(task)
    if run_config is None:
        run_config = run_config_of(task, options, trainer_options)
    # what config.json holds, compared as such on resume (a callable by its name)
    run_config = json.loads(json.dumps(run_config, default=lambda x: getattr(x, "__qualname__", None) or repr(x)))

    with run_context(options.seed):
        if resume is None and callable(getattr(task, "reset_run", None)):
            task.reset_run()  # a new run starts from the task's first episode
        if on_ray:
            return train_on_ray(
                task,
                options,
                run_config,
                trainer_options=trainer_options,
                resume=resume,
                on_batch=on_batch,
                agents=agents,
            )
        return run_local(
            task, options, run_config, trainer_options=trainer_options, resume=resume, on_batch=on_batch, agents=agents
        )


def run_config_of(task: Any, options: TrainOptions, trainer_options: Mapping[str, Any] | None = None) -> dict:
    """What a run's ``config.json`` holds: the task's name, the options that define the run
    (:meth:`TrainOptions.saved`) and the trainer options."""
    return {"env": task.name, **options.saved(), "trainer_options": dict(trainer_options or {})}
