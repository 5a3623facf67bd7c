"""train.py: the CLI, TensorBoard tags, results.json and the printed table."""

from __future__ import annotations

import json
import subprocess
import sys
import typing
from pathlib import Path

import pytest

import train
from torch_mpcrl.envs import ENVS
from torch_mpcrl.explore import EXPLORERS

ROOT = Path(__file__).resolve().parents[1]
ALLOWED_PREFIXES = {
    "charts",
    "losses",
    "theta",
    "params",
    "cost",
    "idw",
    "explore",
    "eval",
    "rollout",
    "solver",
    "figures",
    "hparam",
}


def run_cli(*argv: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *argv],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=check,
        timeout=600,
    )


def test_registries_match_the_cli_choices():
    from torch_mpcrl.training import TrainOptions
    from torch_mpcrl.training.cli import BUILTIN_ENVS, CommandLine
    from torch_mpcrl.training.options import EXPLORE_GROUPS, EXPLORER_NAMES

    hints = typing.get_type_hints(TrainOptions)
    assert set(typing.get_args(hints["explore"])) == set(EXPLORERS) | set(EXPLORE_GROUPS)
    assert set(EXPLORER_NAMES) == set(EXPLORERS) and set(BUILTIN_ENVS) == set(ENVS)
    for name in ENVS:
        assert name in CommandLine.__dataclass_fields__["env"].metadata["help"]


@pytest.fixture(scope="module")
def lqr_run(tmp_path_factory):
    logdir = tmp_path_factory.mktemp("runs")
    proc = run_cli(
        "--env", "lqr", "--explore", "all", "--seeds", "2", "--batches", "2", "--logdir", str(logdir), "--no-progress"
    )
    (run_dir,) = logdir.iterdir()
    return run_dir, proc.stdout


def test_results_json_matches_the_printed_table(lqr_run):
    run_dir, stdout = lqr_run
    results = json.loads((run_dir / "results.json").read_text())
    agents = results["agents"]
    assert {(a["explore"], a["seed"]) for a in agents} == {
        (e, s) for e in ("variance", "param", "action") for s in (0, 1)
    }
    for a in agents:
        assert a["steps"] == 400 and a["sigma"] == 0.1 and a["exploitation_steps"] == 20
    for explore in ("variance", "param", "action"):
        costs = [a["exploration_cost"] for a in agents if a["explore"] == explore]
        exploit = [a["exploitation_cost"] for a in agents if a["explore"] == explore]
        line = next(ln for ln in stdout.splitlines() if ln.startswith(explore + " "))
        assert f"{sum(costs) / 2:.3f}" in line
        assert f"{sum(exploit) / 2:.4f}" in line
    assert (run_dir / "exploration.png").stat().st_size > 1000
    assert list(run_dir.glob("checkpoint_*.pt"))


def test_tensorboard_tags(lqr_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir, _ = lqr_run
    acc = EventAccumulator(str(run_dir / "variance_seed0"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in (
        "idw/variance_mean",
        "idw/variance_std",
        "params/update_norm",
        "cost/batch",
        "losses/td_error",
        "theta/x_ref_0",
        "theta/V0",
        "rollout/state_0_mean",
        "charts/SPS",
        "eval/exploitation_cost",
    ):
        assert tag in tags, tag
    assert [e.step for e in acc.Scalars("cost/batch")] == [200, 400]
    # the values are the run's: the last theta/V0 is the final theta (float32 in the event file)
    results = json.loads((run_dir / "results.json").read_text())
    final = {a["name"]: a["theta"] for a in results["agents"]}
    v0 = results["theta_names"].index("V0")
    assert acc.Scalars("theta/V0")[-1].value == pytest.approx(final["variance_seed0"][v0], rel=1e-6, abs=1e-7)
    stage = [e.value for e in acc.Scalars("cost/stage_mean")]
    assert stage == pytest.approx([e.value / 200 for e in acc.Scalars("cost/batch")], rel=1e-6)
    # idw/variance_* start once the data set holds points: after the first batch
    assert [e.step for e in acc.Scalars("idw/variance_mean")] == [400]
    for sub in run_dir.iterdir():
        if sub.is_dir():
            a = EventAccumulator(str(sub))
            a.Reload()
            for tag in a.Tags()["scalars"]:
                assert tag.split("/")[0] in ALLOWED_PREFIXES, tag
    assert "idw/variance_mean" not in EventAccumulator(str(run_dir / "param_seed0")).Reload().Tags()["scalars"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--env", "pong"], "expected one of ['cartpole', 'lqr'] or package.module:factory"),
        (["--explore", "boltzmann"], "invalid choice"),
        (["--sigma", "-1"], "--sigma must be finite numbers >= 0"),
        (["--sigma", "0.1,abc"], "--sigma must be finite numbers >= 0"),
        (["--env", "lqr", "--p", "200"], "--p must satisfy"),
        (["--max-samples", "0"], "--max-samples must be an integer >= 1"),
        (["--seeds", "0"], "--seeds must be an integer >= 1"),
        (["--logdir", "{file}/runs"], "not a writable folder"),
    ],
)
def test_bad_arguments_exit_with_code_2(argv, message, tmp_path, capsys):
    """In-process (tests/test_cli_validation.py runs such cases through a subprocess too)."""
    (tmp_path / "file").write_text("not a folder")
    code = train.main(
        [*[a.format(file=tmp_path / "file") for a in argv], "--logdir", str(tmp_path / "runs")]
        if "--logdir" not in argv
        else [a.format(file=tmp_path / "file") for a in argv]
    )
    assert code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_sigma_sweep_marks_the_best_sigma(tmp_path):
    proc = run_cli(
        "--env",
        "lqr",
        "--explore",
        "param",
        "--sigma",
        "0.05,0.2",
        "--batches",
        "1",
        "--logdir",
        str(tmp_path),
        "--no-progress",
    )
    (run_dir,) = tmp_path.iterdir()
    agents = json.loads((run_dir / "results.json").read_text())["agents"]
    assert sorted(a["name"] for a in agents) == ["param_sigma0.05_seed0", "param_sigma0.2_seed0"]
    rows = [ln for ln in proc.stdout.splitlines() if ln.startswith("param ")]
    assert len(rows) == 2 and sum("<- best sigma" in r for r in rows) == 1
    best = min(agents, key=lambda a: a["exploration_cost"])
    assert next(r for r in rows if "<- best sigma" in r).split()[1] == f"{best['sigma']:g}"


def test_cli_results_equal_a_directly_driven_trainer(lqr_run):
    """The refactor keeps the built-in results: train.py == LockstepQLearning driven by hand (to 1e-12)."""
    from torch_mpcrl.envs import make
    from torch_mpcrl.training import AgentSpec, LockstepQLearning

    run_dir, _ = lqr_run
    results = json.loads((run_dir / "results.json").read_text())
    assert results["complete"] is True
    task = make("lqr")
    agents = [AgentSpec(e, s, 0.1) for e in ("variance", "param", "action") for s in (0, 1)]
    trainer = LockstepQLearning(task, agents, alpha=0.1, batch_length=200, p=10, max_samples=5000, update="step")
    for _ in range(2):
        trainer.run_batch()
    exploit, _, _ = trainer.exploit(20)
    assert [r["name"] for r in results["agents"]] == [a.name for a in agents]
    for i, r in enumerate(results["agents"]):
        assert r["theta"] == pytest.approx(trainer.theta_tilde[i].tolist(), abs=1e-12, rel=0)
        assert r["exploration_cost"] == pytest.approx(trainer.exploration_cost[i].item(), abs=1e-12, rel=0)
        assert r["exploitation_cost"] == pytest.approx(exploit[i].item(), abs=1e-12, rel=0)


def test_python_api_trains_a_users_task_and_resume_of_a_finished_run_changes_nothing(tmp_path):
    from test_task import _UserTask

    import torch_mpcrl

    result = torch_mpcrl.train(_UserTask(), explore="all", seeds=2, logdir=tmp_path, progress=False)
    assert isinstance(result, torch_mpcrl.TrainResult) and not result.already_finished
    assert result.run_dir.parent == tmp_path and result.run_dir.name.startswith("integrator-all-")
    saved = json.loads((result.run_dir / "results.json").read_text())
    assert saved["agents"] == json.loads(json.dumps(result.records))
    assert [r["steps"] for r in result.records] == [20] * 6  # defaults: 2 batches of 10 steps
    assert all(r["exploitation_steps"] == 5 for r in result.records)
    config = json.loads((result.run_dir / "config.json").read_text())
    assert config["env"] == "integrator" and config["explore"] == "all"
    before = {p: p.stat().st_mtime_ns for p in result.run_dir.rglob("*") if p.is_file()}
    again = torch_mpcrl.train(
        _UserTask(), explore="all", seeds=2, logdir=tmp_path, progress=False, resume=result.run_dir
    )
    assert again.already_finished and again.trainer is None and again.records == saved["agents"]
    after = {p: p.stat().st_mtime_ns for p in result.run_dir.rglob("*") if p.is_file()}
    assert after == before  # no rewritten results, no new TensorBoard event file
    with pytest.raises(ValueError, match="another configuration"):
        torch_mpcrl.train(_UserTask(), explore="param", seeds=2, logdir=tmp_path, progress=False, resume=result.run_dir)


def test_python_api_refuses_bad_options_with_every_problem(tmp_path):
    from test_task import _UserTask

    import torch_mpcrl

    with pytest.raises(ValueError) as info:
        torch_mpcrl.train(_UserTask(), seeds=0, sigma=[0.1, 0.1], alpha=float("nan"), logdir=tmp_path)
    msg = str(info.value)
    assert "seeds must be an integer >= 1" in msg and "sigma lists 0.1 more than once" in msg
    assert "alpha must be a finite number > 0" in msg
    assert not list(tmp_path.iterdir())
    with pytest.raises(TypeError, match="is not a torch_mpcrl.Task"):
        torch_mpcrl.train(object(), logdir=tmp_path)


def test_the_example_env_passes_check_env():
    from gymnasium.utils.env_checker import check_env

    from examples.mass_spring import MassSpringDamper, make_task

    check_env(MassSpringDamper())
    import torch_mpcrl

    torch_mpcrl.check_task(make_task(episode_length=10))


def test_the_example_trains_from_python_and_through_train_py(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ex = subprocess.run(
        [
            sys.executable,
            str(ROOT / "examples" / "mass_spring.py"),
            "--batches",
            "2",
            "--episode-length",
            "10",
            "--seeds",
            "1",
            "--logdir",
            str(tmp_path / "py"),
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert ex.returncode == 0, ex.stderr
    (run_dir,) = (tmp_path / "py").iterdir()
    results = json.loads((run_dir / "results.json").read_text())
    assert results["complete"] and [a["name"] for a in results["agents"]] == [
        "variance_seed0",
        "param_seed0",
        "action_seed0",
    ]
    assert results["theta_names"] == ["x_ref", "u_ref", "V0"]

    logdir = tmp_path / "cli"
    proc = run_cli(
        "--env",
        "examples.mass_spring:make_task",
        "--task-option",
        "episode_length=10",
        "--explore",
        "variance",
        "--batches",
        "2",
        "--logdir",
        str(logdir),
        "--no-progress",
    )
    (run_dir,) = logdir.iterdir()
    assert run_dir.name.startswith("mass_spring-variance-")
    assert f"run folder: {run_dir}" in proc.stdout
    config = json.loads((run_dir / "config.json").read_text())
    assert config["env"] == "examples.mass_spring:make_task" and config["task_options"] == {"episode_length": 10}
    acc = EventAccumulator(str(run_dir / "variance_seed0"))
    acc.Reload()
    assert [e.step for e in acc.Scalars("cost/batch")] == [10, 20]
    again = run_cli("--resume", str(run_dir), "--no-progress")
    assert "has already finished; nothing was changed" in again.stderr


def test_cartpole_cli_results_equal_a_directly_driven_trainer(tmp_path):
    from torch_mpcrl.envs import make
    from torch_mpcrl.training import AgentSpec, LockstepQLearning

    run_cli(
        "--env",
        "cartpole",
        "--explore",
        "param",
        "--seeds",
        "2",
        "--batches",
        "2",
        "--p",
        "5",
        "--task-option",
        "episode_length=15",
        "--exploitation-steps",
        "10",
        "--logdir",
        str(tmp_path),
        "--no-progress",
    )
    (run_dir,) = tmp_path.iterdir()
    records = json.loads((run_dir / "results.json").read_text())["agents"]
    task = make("cartpole", episode_length=15)
    agents = [AgentSpec("param", s, 0.1) for s in (0, 1)]
    trainer = LockstepQLearning(task, agents, alpha=0.05, batch_length=15, p=5, max_samples=5000, update="batch")
    for _ in range(2):
        trainer.run_batch()
    exploit, _, _ = trainer.exploit(10)
    for i, r in enumerate(records):
        assert r["theta"] == pytest.approx(trainer.theta_tilde[i].tolist(), abs=1e-12, rel=0)
        assert r["exploration_cost"] == pytest.approx(trainer.exploration_cost[i].item(), abs=1e-12, rel=0)
        assert r["exploitation_cost"] == pytest.approx(exploit[i].item(), abs=1e-12, rel=0)


def test_a_users_task_interrupted_through_the_cli_resumes_exactly(tmp_path, monkeypatch, capsys):
    import signal

    from torch_mpcrl.training import LockstepQLearning

    argv = [
        "--env",
        "examples.mass_spring:make_task",
        "--task-option",
        "episode_length=10",
        "--explore",
        "all",
        "--batches",
        "3",
        "--save-every",
        "1",
        "--no-progress",
    ]
    assert train.main([*argv, "--logdir", str(tmp_path / "full")]) == 0
    real = LockstepQLearning.run_batch

    def ctrl_c_after_the_first_batch(self):
        log = real(self)
        if self.batch == 1:
            signal.raise_signal(signal.SIGINT)  # as a Ctrl-C would: the batch finishes, a checkpoint is written
        return log

    monkeypatch.setattr(LockstepQLearning, "run_batch", ctrl_c_after_the_first_batch)
    assert train.main([*argv, "--logdir", str(tmp_path / "cut")]) == 130
    err = capsys.readouterr().err
    (run_dir,) = (tmp_path / "cut").iterdir()
    assert "checkpoint written at step 10" in err and f"--resume {run_dir}" in err
    assert not (run_dir / "results.json").exists()
    monkeypatch.setattr(LockstepQLearning, "run_batch", real)
    assert train.main(["--resume", str(run_dir), "--no-progress"]) == 0
    (full_dir,) = (tmp_path / "full").iterdir()
    full = json.loads((full_dir / "results.json").read_text())["agents"]
    resumed = json.loads((run_dir / "results.json").read_text())["agents"]
    for a, b in zip(full, resumed):
        assert a["name"] == b["name"]
        assert a["theta"] == pytest.approx(b["theta"], abs=1e-12, rel=0)
        assert a["exploration_cost"] == pytest.approx(b["exploration_cost"], abs=1e-12, rel=0)
        assert a["exploitation_cost"] == pytest.approx(b["exploitation_cost"], abs=1e-12, rel=0)
