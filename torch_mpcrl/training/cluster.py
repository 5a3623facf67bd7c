"""A run's agents spread over Ray: lockstep groups as Ray Tune trials, one run folder.

``train(task, ..., ray="")`` (``train.py ... --ray [ADDRESS]``) splits the agents
of a run (every explorer x sigma x seed, in the order of a local run) into
lockstep groups of ``agents_per_worker`` and runs each group as one Ray Tune
trial on one CPU. A trial is :func:`torch_mpcrl.train` on its group's agents:
the same training loop, TensorBoard scalars, checkpoints and results as a local
run. Every draw of an agent comes from its own generator, seeded from its
explorer, seed and sigma, and agents in lockstep do not interact, so an agent's
result does not depend on its group: a Ray run gives the local run's theta and
costs (up to the last bits of the batched solves, about 1e-15, which depend on
the batch's size).

The run folder is a local run's, plus the groups:

=====================  ===================================================================
``<agent>/``            one TensorBoard run per agent (in ``groups/`` while its group trains)
``config.json``         the run's configuration, as for a local run
``cluster.json``        ``agents_per_worker`` and each group's agents (what a resume keeps)
``groups/gNNN/``        each group's own run folder: its config.json and checkpoints
``ray/tune-K/``         Ray Tune's experiment folder of the K-th start (K > 1 after a resume)
``results.json``        every agent's record, the same schema as a local run
``trajectories.npz``    states and actions of every agent, as for a local run
``*.png``               the trajectory figures over all agents
=====================  ===================================================================

Fault tolerance: a trial whose worker dies (a killed process, a lost node) is
restarted by Tune (``FailureConfig(max_failures=3)``) and its ``train`` call
resumes the group from the group's newest checkpoint, the project's own
checkpoint format; a lock file keeps one process per group folder. A stopped
run (Ctrl-C, a killed driver) continues with ``resume=RUN_DIR``: the groups
that finished stay as they are, the others resume from their checkpoints. A
failure inside the training (an MPC solve, a non-finite update) is not retried:
it would repeat; it stops the run with the group's message.

On several machines the run folder must be on a file system every node mounts
(the same holds for Tune's ``storage_path``), and the task's code must be
importable on every node.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from torch_mpcrl.training.agents import agent_specs
from torch_mpcrl.training.loop import run_context, run_local
from torch_mpcrl.training.options import OptionsError, TrainOptions
from torch_mpcrl.training.qlearning import AgentSpec, TrainingError
from torch_mpcrl.training.results import TrainResult, finished_results, read_json, run_figures, write_json
from torch_mpcrl.training.run_folder import Interrupted, RunFolderError, hold_run_folder, new_run_dir, read_run_config

__all__ = ["train_on_ray", "check_ray", "split_groups", "is_cluster_run", "CLUSTER_FILE", "GroupFailed"]

CLUSTER_FILE = "cluster.json"
_MAX_FAILURES = 3


class GroupFailed(RuntimeError):
    """A group of a Ray run could not be trained (the message names it and says why); its checkpoints stay."""


def is_cluster_run(run_dir: str | os.PathLike | None) -> bool:
    """Whether ``run_dir`` is the folder of a Ray run (it holds ``cluster.json``)."""
    return run_dir is not None and (Path(run_dir) / CLUSTER_FILE).is_file()


def check_ray() -> None:
    """Raise :class:`OptionsError` (naming the ``ray`` option) if Ray Tune cannot be imported."""
    try:
        import ray as _ray  # noqa: F401
        from ray import tune as _unused  # noqa: F401
    except ImportError:
        raise OptionsError(['{ray} needs Ray Tune: pip install -e ".[ray]" (or pip install "ray[tune]")']) from None


def split_groups(agents: Sequence[AgentSpec], agents_per_worker: int) -> list[list[AgentSpec]]:
    """Consecutive lockstep groups of at most ``agents_per_worker`` agents, in run order.

    A group never mixes the open choices of a sweep (one trainer has one setting),
    so each combination of a sweep starts a new group.
    """
    if agents_per_worker < 1:
        raise ValueError(f"agents_per_worker must be >= 1; got {agents_per_worker}")
    groups: list[list[AgentSpec]] = []
    for a in agents:
        if not groups or len(groups[-1]) == agents_per_worker or groups[-1][-1].choices != a.choices:
            groups.append([])
        groups[-1].append(a)
    return groups


# ----------------------------------------------------------------------------- the driver
def train_on_ray(
    task: Any,
    options: TrainOptions,
    run_config: Mapping[str, Any],
    *,
    trainer_options: Mapping[str, Any] | None = None,
    resume: str | os.PathLike | None = None,
    on_batch=None,
    agents: Sequence[AgentSpec] | None = None,
    max_failures: int = _MAX_FAILURES,
):
    """Train the agents of a run as lockstep groups on Ray; what :func:`torch_mpcrl.train` calls for ``ray=``.

    Parameters
    ----------
    task : Task
        The task; each trial gets its own copy (pickled).
    options : TrainOptions
        The checked options of the run; ``options.ray`` is the address (``""`` or None: a new
        local Ray on this machine's CPUs; ``"auto"``: the cluster running here (``ray start
        --head``); else a cluster's address; an already initialised Ray is used as it is),
        ``options.agents_per_worker`` the agents per lockstep group (one trial, one CPU; a
        resume keeps the run's groups), ``logdir`` and ``progress`` as for a local run.
    run_config : mapping
        What ``config.json`` records (JSON values), as for a local run.
    trainer_options : mapping, optional
        Passed to every group's trainer (callables must pickle, e.g. with cloudpickle).
    resume
        As for :func:`~torch_mpcrl.train`; the progress line counts agents done,
        agent-steps per second over the cluster and the time left.
    max_failures : int
        Restarts of a trial whose worker died (Tune's ``FailureConfig``).

    Returns
    -------
    TrainResult
        With ``trainer=None`` (the trainers lived in the workers).

    Raises
    ------
    ValueError
        For ``on_batch`` or ``agents`` (not available on Ray), a task over a fixed
        number of envs, a bad ``agents_per_worker``, or Ray Tune missing.
    RunFolderError
        When ``resume`` names a folder that is not this run's.
    GroupFailed
        When a group's training failed (not retried) or its worker died more
        than ``max_failures`` times; the groups' checkpoints stay and
        ``resume`` continues once the cause is fixed.
    Interrupted
        When the run was stopped (Ctrl-C) before every group finished.
    """
    if on_batch is not None:
        raise ValueError(
            "on_batch is not available with ray (the batches run in the workers); read the "
            "run's TensorBoard scalars instead"
        )
    if agents is not None:
        raise ValueError("agents cannot be given with ray: a Ray run trains every agent of its options")
    if getattr(task, "num_envs", None) is not None:
        raise ValueError(
            "a task over a fixed number of envs (one per agent) cannot be split into Ray groups; "
            "give from_gymnasium an env factory"
        )
    check_ray()
    address, agents_per_worker = options.ray, options.agents_per_worker
    run_config = dict(run_config)
    all_agents = agent_specs(task, options)
    names = [a.name for a in all_agents]

    # --- the run folder: a new one with its groups, or the one to resume
    if resume is not None:
        run_dir = Path(resume)
        if read_run_config(run_dir) != run_config:
            raise RunFolderError(
                f"--resume {run_dir}: its config.json belongs to another configuration than the "
                "one given (resume with the run's own options)"
            )
        if not is_cluster_run(run_dir):
            raise RunFolderError(f"--resume {run_dir}: a local run (no {CLUSTER_FILE}); resume it without ray")
        layout = read_json(run_dir / CLUSTER_FILE)
        groups = {g["name"]: [AgentSpec(**a) for a in g["agents"]] for g in layout["groups"]}
        if [a.name for g in groups.values() for a in g] != names:
            raise RunFolderError(f"--resume {run_dir}: {CLUSTER_FILE} lists other agents than the run's options")
        if agents_per_worker not in (1, layout["agents_per_worker"]):
            raise ValueError(
                f"--resume {run_dir} keeps its groups of {layout['agents_per_worker']} agents; "
                f"do not pass agents_per_worker={agents_per_worker}"
            )
        done = finished_results(run_dir)
        if done is not None:
            return TrainResult.finished(done, run_dir, task.name)
    else:
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        run_dir = new_run_dir(Path(options.logdir), f"{task.name}-{options.explore}-{stamp}")
        groups = {f"g{k:03d}": g for k, g in enumerate(split_groups(all_agents, agents_per_worker))}
        for name, group in groups.items():
            gdir = run_dir / "groups" / name
            gdir.mkdir(parents=True)
            write_json(gdir / "config.json", _group_config(run_config, name, group))
        write_json(run_dir / "config.json", run_config)
        write_json(
            run_dir / CLUSTER_FILE,
            {
                "agents_per_worker": agents_per_worker,
                "groups": [{"name": n, "agents": [dataclasses.asdict(a) for a in g]} for n, g in groups.items()],
            },
        )
    run_dir = run_dir.resolve()

    # --- the groups still to train, as Tune trials
    todo = [n for n in groups if finished_results(run_dir / "groups" / n) is None]
    if todo:
        try:
            outcome = _fit(
                task,
                options,
                run_config,
                trainer_options,
                run_dir,
                groups,
                todo,
                address,
                options.progress,
                max_failures,
                total_batches=options.batches or task.defaults.total_batches,
                batch_length=int(task.batch_length),
            )
        except KeyboardInterrupt:  # e.g. a second Ctrl-C while Tune stops its trials
            raise Interrupted(
                "interrupted: each group keeps its newest checkpoint", run_dir, _newest_step(run_dir, todo), "training"
            ) from None
        failed = {n: why for n, why in outcome.items() if why}
        if failed:
            lines = "; ".join(f"group {n} ({', '.join(a.name for a in groups[n])}): {why}" for n, why in failed.items())
            raise GroupFailed(
                f"Ray run {run_dir}: {lines}. The groups' checkpoints are kept: where the cause can "
                f"be fixed, continue with resume (python train.py --resume {run_dir})"
            )
        left = [n for n in groups if finished_results(run_dir / "groups" / n) is None]
        if left:
            raise Interrupted(
                f"interrupted: groups {left} stopped at their newest checkpoints",
                run_dir,
                _newest_step(run_dir, left),
                "training",
            )

    # --- one run folder: the agents' TensorBoard runs, results.json, trajectories, figures
    return _merge(task, run_dir, groups)


def _group_config(run_config: Mapping[str, Any], name: str, group: Sequence[AgentSpec]) -> dict:
    """The config.json of one group's run folder: the run's configuration and which agents it trains."""
    return json.loads(json.dumps({**run_config, "ray_group": name, "ray_agents": [a.name for a in group]}))


def _newest_step(run_dir: Path, groups: Sequence[str]) -> int:
    steps = [int(p.stem.split("_")[1]) for n in groups for p in (run_dir / "groups" / n).glob("checkpoint_*.pt")]
    return min(steps) if steps else 0


def _tune():
    """Ray Tune's names this module uses: ``tune`` and ``report`` (``ray.train.report`` before Ray 2.41)."""
    from ray import tune

    report = getattr(tune, "report", None)
    if report is None or not hasattr(tune, "RunConfig"):
        from ray import train as _train

        report = _train.report
        for name in ("RunConfig", "FailureConfig"):
            if not hasattr(tune, name):
                setattr(tune, name, getattr(_train, name))
    return tune, report


def _init_ray(address: str | None) -> bool:
    """Connect to (or start) Ray unless this process already did; True when this call started it."""
    import ray

    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = {"include_dashboard": False, "configure_logging": True, "logging_level": "warning"}
    if address in (None, ""):
        ray.init(address="local", **kwargs)
    else:
        ray.init(address=address, **kwargs)
    return True


def _fit(
    task,
    options,
    run_config,
    trainer_options,
    run_dir: Path,
    groups,
    todo,
    address,
    progress: bool,
    max_failures: int,
    total_batches: int,
    batch_length: int,
) -> dict[str, str | None]:
    """Run the groups ``todo`` as Tune trials; ``{group: None if it finished, else why not}``."""
    import ray
    from ray.tune.logger import JsonLoggerCallback

    tune, _ = _tune()

    # Tune's results as JSON only (no TensorBoard files of its own in the run folder), and no status table
    env = {"TUNE_DISABLE_AUTO_CALLBACK_LOGGERS": "1", "RAY_AIR_NEW_OUTPUT": "0"}
    previous = {k: os.environ.get(k) for k in env}
    os.environ.update({k: os.environ.get(k, v) for k, v in env.items()})
    started = False
    try:
        started = _init_ray(address)
        storage = run_dir / "ray"
        storage.mkdir(exist_ok=True)
        k = 1 + len([p for p in storage.iterdir() if p.name.startswith("tune-")])
        plan = {
            "run_dir": str(run_dir),
            "options": options,
            "run_config": dict(run_config),
            "agents": {n: [dataclasses.asdict(a) for a in groups[n]] for n in todo},
        }
        trainable = tune.with_resources(
            tune.with_parameters(_trial, task=task, plan=plan, trainer_options=dict(trainer_options or {})), {"cpu": 1}
        )
        total_agents = sum(len(g) for g in groups.values())
        per_group = {n: total_batches * batch_length * len(groups[n]) for n in groups}
        done_before = {n: per_group[n] for n in groups if n not in todo}
        callback = _Progress(
            per_group,
            {n: len(groups[n]) for n in groups},
            done_before,
            total_agents,
            f"{run_config.get('env', task.name)}/{options.explore} on Ray",
            progress,
        )
        tuner = tune.Tuner(
            trainable,
            param_space={"group": tune.grid_search(list(todo))},
            tune_config=tune.TuneConfig(num_samples=1, reuse_actors=False),
            run_config=tune.RunConfig(
                name=f"tune-{k}",
                storage_path=str(storage),
                verbose=0,
                failure_config=tune.FailureConfig(max_failures=max_failures),
                callbacks=[callback, JsonLoggerCallback()],
            ),
        )
        try:
            grid = tuner.fit()
        finally:
            callback.close()
        outcome: dict[str, str | None] = {}
        for result in grid:
            name = result.config["group"]
            metrics = result.metrics or {}
            if metrics.get("error"):
                outcome[name] = metrics["error"] + (
                    " (a resume would repeat it: start a new run with other settings, e.g. a smaller alpha)"
                    if metrics.get("repeats")
                    else ""
                )
            elif result.error is not None:
                outcome[name] = (
                    f"its worker failed more than {max_failures} times ({type(result.error).__name__}: "
                    f"{str(result.error).strip().splitlines()[-1] if str(result.error).strip() else ''})"
                )
            else:
                outcome[name] = None
        return outcome
    finally:
        if started:
            ray.shutdown()
        for key, v in previous.items():  # the caller's environment as it was
            if v is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = v


class _ProgressBase:
    """The one progress line: agent-steps over every group, agents done, ETA (tqdm on stderr)."""

    def __init__(self, per_group, sizes, done_before, total_agents, desc, show):
        self.per_group, self.sizes, self.total_agents = per_group, sizes, total_agents
        self.steps = dict(done_before)
        self.finished = set(done_before)
        self.bar = None
        if show:
            from tqdm import tqdm

            self.bar = tqdm(
                total=sum(per_group.values()),
                initial=sum(self.steps.values()),
                unit="agent-step",
                desc=desc,
                dynamic_ncols=True,
                smoothing=0.1,
            )
            self._postfix()

    def _postfix(self):
        done = sum(self.sizes[n] for n in self.finished)
        self.bar.set_postfix_str(f"agents done {done}/{self.total_agents}", refresh=True)

    def result(self, result: Mapping[str, Any]) -> None:
        name = result.get("group")
        if name not in self.per_group:
            return
        self.steps[name] = int(result.get("agent_steps", 0))
        if result.get("finished"):
            self.finished.add(name)
        if self.bar is not None:
            new = sum(self.steps.values())
            if new >= self.bar.n:
                self.bar.update(new - self.bar.n)
            else:  # a restarted trial went back to its checkpoint
                self.bar.n = new
            self._postfix()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _progress_class():
    tune, _ = _tune()

    class Progress(_ProgressBase, tune.Callback):
        def on_trial_result(self, iteration, trials, trial, result, **info):
            self.result(result)

    return Progress


def _Progress(*args):
    return _progress_class()(*args)


# ----------------------------------------------------------------------------- one trial
def _trial(config: Mapping[str, Any], task=None, plan=None, trainer_options=None) -> None:
    """One Tune trial: one group's agents trained as a local run, in (and resumed from) the group's folder."""
    import torch

    name = config["group"]
    agents = [AgentSpec(**a) for a in plan["agents"][name]]
    gdir = Path(plan["run_dir"]) / "groups" / name
    opts = plan["options"]
    torch.set_num_threads(1)  # one CPU per trial; the local run's default too
    _, report_to_tune = _tune()

    def report(trainer, log, run_dir):
        report_to_tune(
            {
                "group": name,
                "agent_steps": trainer.global_step * len(agents),
                "finished": False,
                "batch_cost_mean": float(log.cost.mean()),
            }
        )

    # a sweep's combination is the group's own setting; the group trains here, in its folder
    group_options = dataclasses.replace(
        opts, sweep=None, ray=None, logdir=str(gdir.parent), progress=False, **dict(agents[0].choices)
    )
    with hold_run_folder(gdir, wait=True):  # waits while another process (a dying worker) holds it
        try:
            with run_context(group_options.seed):
                result = run_local(
                    task,
                    group_options,
                    _group_config(plan["run_config"], name, agents),
                    trainer_options=trainer_options,
                    resume=gdir,
                    on_batch=report,
                    agents=agents,
                    first_start_expected=True,
                )
        except (TrainingError, RunFolderError, ValueError, TypeError) as err:  # would repeat: not retried
            repeats = isinstance(err, TrainingError) and err.__cause__ is None  # a non-finite update comes back
            report_to_tune(
                {
                    "group": name,
                    "agent_steps": 0,
                    "finished": False,
                    "error": f"{type(err).__name__}: {err}",
                    "repeats": repeats,
                }
            )
            return
    steps = max((r["steps"] for r in result.records), default=0)
    report_to_tune({"group": name, "agent_steps": steps * len(agents), "finished": True, "error": ""})


# ----------------------------------------------------------------------------- one run folder
def _merge(task, run_dir: Path, groups: Mapping[str, Sequence[AgentSpec]]):
    """The groups' folders into the run's: TensorBoard runs moved up, results.json, trajectories.npz, figures."""
    results: dict[str, dict] = {}
    for n in groups:
        res = finished_results(run_dir / "groups" / n)
        if res is None:
            raise GroupFailed(f"Ray run {run_dir}: group {n} has no finished results.json")
        results[n] = res
    records, settings = [], None
    for name, res in results.items():
        expected = [a.name for a in groups[name]]
        got = [r["name"] for r in res["agents"]]
        if got != expected:
            raise GroupFailed(f"Ray run {run_dir}: group {name} holds the results of {got}, not of {expected}")
        records += res["agents"]
        if settings is None:
            settings = dict(res["settings"])
        elif settings.get("max_samples") is None:  # a group without variance agents has no IDW data set
            settings["max_samples"] = res["settings"].get("max_samples")
    first = next(iter(results.values()))
    for name, group in groups.items():  # the agents' TensorBoard runs, where a local run has them
        for agent in group:
            src, dst = run_dir / "groups" / name / agent.name, run_dir / agent.name
            if src.is_dir() and not dst.exists():
                os.replace(src, dst)
    arrays: dict[str, list] = {}
    for name in groups:
        with np.load(run_dir / "groups" / name / "trajectories.npz") as npz:
            for key in npz.files:
                arrays.setdefault(key, []).append(npz[key])
    traj = {k: np.concatenate(v, axis=0) for k, v in arrays.items()}
    np.savez_compressed(run_dir / "trajectories.npz", **traj)  # type: ignore[arg-type]  # numpy's stub: **kwds
    run_figures(run_dir, task, records, traj)
    out = {
        "env": first["env"],
        "theta_names": first["theta_names"],
        "settings": settings,
        "agents": records,
        "complete": True,
    }
    write_json(run_dir / "results.json", out)
    return TrainResult(records, run_dir, out["env"], list(out["theta_names"]), dict(settings or {}), None)
