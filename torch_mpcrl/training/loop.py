"""One run in this process, as it happens: the trainer, the run folder, the batches, the results.

:func:`run_local` reads top to bottom as one run does: the agents and the trainer
are built, the run folder is opened (or resumed), then each batch is
``trainer.run_batch()`` (Algorithm 1, lines 4-17), its TensorBoard scalars and,
every ``save_every`` batches, a checkpoint. After the last batch the training's
results are written (``results.json`` with ``"complete": false``) before the
noise-free exploitation run, whose costs complete the file.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import inspect
import os
import random
import shutil
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torch_mpcrl.training.agents import agent_specs
from torch_mpcrl.training.lockstep import LockstepQLearning
from torch_mpcrl.training.lockstep_dpg import LockstepDPG
from torch_mpcrl.training.logs import figures, log_batch
from torch_mpcrl.training.options import TrainOptions
from torch_mpcrl.training.qlearning import AgentSpec, BatchLog, TrainingError
from torch_mpcrl.training.results import TrainResult, finished_results, write_json
from torch_mpcrl.training.run_folder import (
    Interrupted,
    RunFolderError,
    StopOnSigint,
    check_config,
    check_writable,
    hold_run_folder,
    load_checkpoint,
    new_run_dir,
    newest_step,
    save_checkpoint,
)

__all__ = ["run_local", "build_trainer", "run_context"]


@contextlib.contextmanager
def run_context(seed: int):
    """Python's, numpy's and torch's global generators seeded with ``seed``, torch's default dtype float64
    (restored after): the conditions every run trains under (its own draws come from the agents' generators)."""
    previous_dtype = torch.get_default_dtype()
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.set_default_dtype(torch.float64)
    try:
        yield
    finally:
        torch.set_default_dtype(previous_dtype)


def build_trainer(
    task: Any, agents: Sequence[AgentSpec], options: TrainOptions, trainer_options: Mapping[str, Any] | None = None
) -> LockstepQLearning | LockstepDPG:
    """The trainer of a run, by ``options.learner``: :class:`LockstepQLearning` or :class:`LockstepDPG`;
    options left ``None`` take the task's defaults.

    With ``options.device`` the task's MPC is moved there first (``task.mpc.to(device)``).

    ``trainer_options`` (e.g. ``lr_scheduler``, an optimizer factory, or DPG's ``features``) are passed on
    as they are.
    """
    d = task.defaults
    o = options
    kwargs: dict[str, Any] = dict(
        alpha=o.alpha or d.alpha,
        batch_length=task.batch_length,
        p=o.p or d.p_step,
        max_samples=o.max_samples or d.idw_max_points,
        update=o.update or d.q_update,
        weighting=o.weighting,
        noise_scale=o.noise_scale,
        beta_a=o.beta_a,
        omega=o.omega,
        variance_states=o.variance_states,
        saturation=o.saturation,
        optimizer=o.optimizer,
        project_bounds=o.project_bounds,
        gn_regularisation=o.gn_regularisation,
    )
    trainer_class: type[LockstepQLearning] | type[LockstepDPG] = LockstepQLearning
    if o.learner == "dpg":
        trainer_class = LockstepDPG
        del kwargs["update"], kwargs["gn_regularisation"]  # Q-learning's (14); DPG updates once per batch
        kwargs.update(dpg_ridge=o.dpg_ridge, dpg_degree=o.dpg_degree, dpg_natural=o.dpg_natural)
    extra = dict(trainer_options or {})
    unknown = sorted(set(extra) - _TRAINER_KEYWORDS[trainer_class])
    if unknown:
        raise ValueError(f"trainer_options: {trainer_class.__name__} takes no {unknown}")
    if o.device is not None:
        task.mpc.to(o.device)  # theta and the model's buffers; the trainer follows the MPC's device
    return trainer_class(task, agents, **{**kwargs, **extra})


_TRAINER_KEYWORDS = {
    cls: set(inspect.signature(cls).parameters) - {"task", "agents"} for cls in (LockstepQLearning, LockstepDPG)
}


def run_local(
    task: Any,
    options: TrainOptions,
    run_config: Mapping[str, Any],
    *,
    trainer_options: Mapping[str, Any] | None = None,
    resume: str | os.PathLike | None = None,
    on_batch: Callable[[Any, BatchLog, Path], None] | None = None,
    agents: Sequence[AgentSpec] | None = None,
    first_start_expected: bool = False,
) -> TrainResult:
    """One run in this process, top to bottom: trainer, run folder, batches, results, exploitation run.

    What :func:`torch_mpcrl.train` does without Ray (and each Ray trial does for its group);
    ``options`` are checked, ``run_config`` is what ``config.json`` holds. ``resume`` of a
    folder without a checkpoint starts from step 0 (with a warning, unless
    ``first_start_expected``: a Ray group's folder before its first checkpoint), its
    earlier TensorBoard events removed.
    """
    from torch.utils.tensorboard import SummaryWriter  # tensorboard: only once a run starts

    # --- the agents and the trainer
    agents = list(agents) if agents is not None else agent_specs(task, options)
    trainer = build_trainer(task, agents, options, trainer_options)
    total = options.batches or task.defaults.total_batches
    steps = options.exploitation_steps or task.defaults.exploitation_steps
    save_every = options.save_every
    logdir, progress = Path(options.logdir), options.progress

    with contextlib.ExitStack() as held:  # the run folder's lock, while this process trains in it
        # --- the run folder: a new one, or the one to resume
        if resume is not None:
            run_dir = Path(resume)
            saved = check_config(run_dir, run_config)
            done = finished_results(run_dir)
            if done is not None:  # nothing to do: leave results and TensorBoard events as they are
                return TrainResult.finished(done, run_dir, task.name)
            check_writable(run_dir)  # before the lock file is written
            held.enter_context(hold_run_folder(run_dir))  # one process trains in a run folder
            ckpt = load_checkpoint(run_dir, saved)
            if ckpt is None:  # killed before its first checkpoint (a Ray trial restarted early): start afresh
                earlier = list(run_dir.glob("*/events.out.tfevents.*"))  # the TensorBoard events of that attempt
                if earlier or not first_start_expected:
                    warnings.warn(
                        f"--resume {run_dir}: no checkpoint in it; training starts from step 0",
                        RuntimeWarning,
                        stacklevel=2,
                    )
                for events in earlier:
                    events.unlink()
            else:
                try:
                    trainer.load_state_dict(ckpt["trainer"])
                    if ckpt.get("task") is not None and callable(getattr(task, "load_state_dict", None)):
                        task.load_state_dict(ckpt["task"])  # e.g. a gymnasium task's reset count
                except (ValueError, KeyError, RuntimeError, IndexError) as err:
                    raise RunFolderError(f"resume {run_dir}: checkpoint does not match its run ({err})") from err
        else:
            ckpt = None
            stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
            try:
                run_dir = new_run_dir(logdir, f"{task.name}-{options.explore}-{stamp}")
            except OSError as err:  # e.g. /proc/x, which os.access calls writable for root
                raise RunFolderError(
                    f"--logdir {logdir} is not a writable folder ({err.strerror or type(err).__name__})"
                ) from err
            try:
                held.enter_context(hold_run_folder(run_dir))
                write_json(run_dir / "config.json", run_config)
                save_checkpoint(run_dir, trainer, run_config)  # step 0: a run killed at once can still resume
            except KeyboardInterrupt:
                shutil.rmtree(run_dir, ignore_errors=True)  # nothing was trained: leave no half-made folder
                raise Interrupted("interrupted during start-up; no run folder was kept", None, 0, "start-up") from None
            except BaseException:
                shutil.rmtree(run_dir, ignore_errors=True)
                raise
        writers: dict = {}
        stop = StopOnSigint()
        bar = None
        try:
            # events after the checkpoint (a killed run may have written some) are purged from TensorBoard
            writers.update(
                {
                    a.name: SummaryWriter(str(run_dir / a.name), purge_step=trainer.global_step + 1 if ckpt else None)
                    for a in trainer.agents
                }
            )
            if trainer.global_step == 0:
                table = "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in run_config.items())
                for w in writers.values():
                    w.add_text("hyperparameters", table)
            if progress:
                from tqdm import tqdm

                bar = tqdm(
                    total=total * trainer.b,
                    initial=trainer.batch * trainer.b,
                    unit="step",
                    desc=f"{task.name}/{options.explore}",
                    dynamic_ncols=True,
                )

            # --- the batches (Algorithm 1): one run_batch, its scalars, sometimes a checkpoint
            with stop:
                while trainer.batch < total:
                    t0 = time.perf_counter()
                    try:
                        log = trainer.run_batch()
                    except TrainingError as err:  # the trainer is back at the start of the failed batch
                        save_checkpoint(run_dir, trainer, run_config)
                        err.run_dir = run_dir
                        err.repeats = err.__cause__ is None  # a non-finite update comes back on resume
                        raise
                    sps = trainer.b * len(trainer.agents) / (time.perf_counter() - t0)
                    log_batch(writers, trainer, log, sps)
                    if bar is not None:
                        bar.update(trainer.b)
                        bar.set_postfix(batch_cost=f"{log.cost.mean().item():.4g}", agent_sps=f"{sps:.0f}")
                    if trainer.batch % save_every == 0 or trainer.batch == total or stop.requested:
                        for w in writers.values():
                            w.flush()
                        try:
                            save_checkpoint(run_dir, trainer, run_config)
                        except OSError as err:  # e.g. a full disk: keep training, the last good checkpoint stays
                            warnings.warn(
                                f"checkpoint at step {trainer.global_step} not written ({err}); training "
                                "goes on and tries again at the next interval",
                                RuntimeWarning,
                                stacklevel=2,
                            )
                    if on_batch is not None:
                        on_batch(trainer, log, run_dir)
                    if stop.requested:
                        raise Interrupted(
                            f"interrupted: checkpoint written at step {trainer.global_step}",
                            run_dir,
                            trainer.global_step,
                            "training",
                        )
        except BaseException as err:
            for w in writers.values():
                w.close()
            if isinstance(err, KeyboardInterrupt) and not isinstance(err, Interrupted):
                # a second Ctrl-C, or one outside a batch: the newest checkpoint stays
                raise Interrupted(
                    f"interrupted: checkpoint at step {newest_step(run_dir)} kept",
                    run_dir,
                    newest_step(run_dir),
                    "training",
                ) from None
            raise
        finally:
            if bar is not None:
                bar.close()

        # --- results of the training, written before the exploitation run
        settings = dict(
            batch_length=trainer.b,
            p=trainer.p,
            alpha=trainer.alpha,
            update=trainer.update,
            max_samples=next(iter(trainer.datasets.values())).max_samples if trainer.datasets else None,
            gamma=trainer.gamma,
            exploitation_steps=steps,
            **({"learner": "dpg"} if options.learner == "dpg" else {}),
        )
        records = [
            dict(
                name=a.name,
                explore=a.explore,
                seed=a.seed,
                sigma=a.sigma,
                **({"choices": dict(a.choices)} if a.choices else {}),
                exploration_cost=trainer.exploration_cost[i].item(),
                exploitation_cost=None,
                steps=trainer.global_step,
                exploitation_steps=steps,
                theta=trainer.theta_tilde[i].tolist(),
            )
            for i, a in enumerate(trainer.agents)
        ]
        results = {
            "env": task.name,
            "theta_names": trainer.mpc.theta_names,
            "settings": settings,
            "agents": records,
            "complete": False,
        }
        try:
            write_json(run_dir / "results.json", results)

            # --- the exploitation run: each agent's learned theta, greedily, from the initial state
            exploit_cost, ex_states, ex_actions = trainer.exploit(steps)
            for i, r in enumerate(records):
                r["exploitation_cost"] = exploit_cost[i].item()
            explo_s = torch.cat([h["states"] for h in trainer.history], 1)
            explo_a = torch.cat([h["actions"] for h in trainer.history], 1)
            np.savez_compressed(
                run_dir / "trajectories.npz",
                agents=np.array([a.name for a in trainer.agents]),
                exploration_states=explo_s.numpy(),
                exploration_actions=explo_a.numpy(),
                exploitation_states=ex_states.float().numpy(),
                exploitation_actions=ex_actions.float().numpy(),
            )
            figures(run_dir, writers, trainer, task, explo_s, explo_a, ex_states, ex_actions)
            for i, (agent, r) in enumerate(zip(trainer.agents, records)):
                w = writers[agent.name]
                w.add_scalar("eval/exploration_cost", r["exploration_cost"], trainer.global_step)
                w.add_scalar("eval/exploitation_cost", r["exploitation_cost"], trainer.global_step)
                w.add_hparams(
                    {
                        "explore": agent.explore,
                        "sigma": agent.sigma,
                        "seed": agent.seed,
                        "env": task.name,
                        "update": trainer.update,
                    },
                    {
                        "hparam/exploration_cost": r["exploration_cost"],
                        "hparam/exploitation_cost": r["exploitation_cost"],
                    },
                    run_name=".",
                )
            results["complete"] = True
            write_json(run_dir / "results.json", results)
        except KeyboardInterrupt:
            raise Interrupted(
                "interrupted during the final exploitation run: the training's results are in "
                f"{run_dir / 'results.json'}",
                run_dir,
                trainer.global_step,
                "exploitation",
            ) from None
        finally:
            for w in writers.values():
                w.close()
        return TrainResult(records, run_dir, task.name, list(trainer.mpc.theta_names), settings, trainer)
