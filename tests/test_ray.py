"""Ray runs (torch_mpcrl.training.cluster): equal to the local run, a killed worker, a resumed run.

One local Ray with 2 CPUs for the module; the drivers run in this process or as
``train.py`` subprocesses that join it (``--ray ADDRESS``). Every wait is bounded.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")
pytest.importorskip("ray.tune")

import train  # noqa: E402
from torch_mpcrl.training import (  # noqa: E402
    AgentSpec,  # noqa: E402
    OptionsError,
    TrainOptions,
)
from torch_mpcrl.training.cluster import split_groups  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# 3 agents (the paper's explorers, one seed), 6 batches of 20 steps; groups of 2: g000 = variance, param; g001 = action
ARGS = [
    "--env",
    "lqr",
    "--explore",
    "all",
    "--seeds",
    "1",
    "--batches",
    "6",
    "--task-option",
    "batch_length=20",
    "--p",
    "5",
    "--save-every",
    "1",
    "--no-progress",
]
GROUPS = ["--agents-per-worker", "2"]
TIMEOUT = 240.0  # seconds any one wait may take


@pytest.fixture(scope="module")
def address():
    ctx = ray.init(num_cpus=2, include_dashboard=False, logging_level="warning")
    try:
        yield ctx.address_info["address"]
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The local run (one process, the three agents in lockstep)."""
    logdir = tmp_path_factory.mktemp("local")
    assert train.main([*ARGS, "--logdir", str(logdir)]) == 0
    (run_dir,) = logdir.iterdir()
    return run_dir


def results(run_dir: Path) -> dict:
    return json.loads((run_dir / "results.json").read_text())


def assert_same_results(ref: Path, got: Path) -> None:
    a, b = results(ref), results(got)
    assert a.keys() == b.keys() and a["complete"] and b["complete"]
    assert (a["env"], a["theta_names"], a["settings"]) == (b["env"], b["theta_names"], b["settings"])
    assert (
        [r["name"] for r in a["agents"]]
        == [r["name"] for r in b["agents"]]
        == ["variance_seed0", "param_seed0", "action_seed0"]
    )
    for x, y in zip(a["agents"], b["agents"]):
        assert x.keys() == y.keys()
        assert {k: v for k, v in x.items() if k not in ("theta", "exploration_cost", "exploitation_cost")} == {
            k: v for k, v in y.items() if k not in ("theta", "exploration_cost", "exploitation_cost")
        }
        # the batched MPC's last bits depend on the batch size (about 1e-16 here), nothing else may differ
        np.testing.assert_allclose(y["theta"], x["theta"], rtol=0, atol=1e-12)
        for key in ("exploration_cost", "exploitation_cost"):
            assert y[key] == pytest.approx(x[key], rel=1e-12, abs=1e-14), key


def tensorboard_steps(run_dir: Path, agent: str) -> list[int]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir / agent))
    acc.Reload()
    return [e.step for e in acc.Scalars("cost/batch")]


def cli(*argv) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, str(ROOT / "train.py"), *argv],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_for(condition, proc: subprocess.Popen | None = None, timeout: float = TIMEOUT):
    start = time.time()
    while time.time() - start < timeout:
        found = condition()
        if found:
            return found
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the driver ended before the point waited for: {proc.communicate()[1][-3000:]}")
        time.sleep(0.005)
    raise AssertionError("the point waited for was not reached in time")


def mid_run(logdir: Path, group: str = "g000"):
    """The run folder once ``group`` has a checkpoint after its first batch and has not finished."""
    dirs = list(logdir.iterdir())
    if not dirs:
        return None
    gdir = dirs[0] / "groups" / group
    done = (gdir / "results.json").exists()
    if not done and any(int(p.stem.split("_")[1]) > 0 for p in gdir.glob("checkpoint_*.pt")):
        return dirs[0]
    return None


def holders(lock: Path) -> list[int]:
    """Processes that have ``lock`` open (the group's worker)."""
    pids = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            if any(os.readlink(f"/proc/{pid}/fd/{fd}") == str(lock) for fd in os.listdir(f"/proc/{pid}/fd")):
                pids.append(int(pid))
        except OSError:
            continue
    return pids


def test_split_and_option_checks():
    agents = [AgentSpec("param", s, 0.1) for s in range(5)]
    assert [[a.seed for a in g] for g in split_groups(agents, 2)] == [[0, 1], [2, 3], [4]]
    assert split_groups(agents, 9) == [agents]
    TrainOptions(ray="", agents_per_worker=3), TrainOptions(ray=None)
    with pytest.raises(OptionsError) as err:
        TrainOptions(ray="", agents_per_worker=0)
    assert (
        err.value.render(lambda n: "--" + n.replace("_", "-")) == "--agents-per-worker must be an integer >= 1; got 0"
    )
    assert train.parse_args(["--env", "lqr", "--ray", "--agents-per-worker", "3"])[1].ray == ""
    assert train.parse_args(["--env", "lqr", "--ray", "auto"])[1].ray == "auto"
    assert train.parse_args(["--env", "lqr"])[1].ray is None


def test_ray_run_equals_the_local_run(address, reference, tmp_path, capsys):
    assert train.main([*ARGS, *GROUPS, "--logdir", str(tmp_path), "--ray", address]) == 0
    out = capsys.readouterr().out
    (run_dir,) = tmp_path.iterdir()
    assert_same_results(reference, run_dir)
    # one run folder as a local run's: per-agent TensorBoard runs, results, trajectories, figures, config
    for name in ("variance_seed0", "param_seed0", "action_seed0"):
        assert tensorboard_steps(run_dir, name) == [20, 40, 60, 80, 100, 120]
    for name in ("config.json", "results.json", "trajectories.npz", "exploration.png", "exploitation.png"):
        assert (run_dir / name).is_file(), name
    config, local = (json.loads((d / "config.json").read_text()) for d in (run_dir, reference))
    assert {**config, "logdir": None} == {**local, "logdir": None}
    with np.load(reference / "trajectories.npz") as a, np.load(run_dir / "trajectories.npz") as b:
        assert a.files == b.files and list(a["agents"]) == list(b["agents"])
        for key in a.files[1:]:
            np.testing.assert_allclose(b[key], a[key], rtol=0, atol=1e-6)  # float32 arrays
    layout = json.loads((run_dir / "cluster.json").read_text())
    assert [[a["explore"] for a in g["agents"]] for g in layout["groups"]] == [["variance", "param"], ["action"]]
    assert "explorer" in out and "variance" in out and f"run folder: {run_dir}" in out
    # resuming a finished Ray run changes nothing
    before = (run_dir / "results.json").read_text()
    assert train.main(["--resume", str(run_dir), "--no-progress"]) == 0
    assert "already finished" in capsys.readouterr().err
    assert (run_dir / "results.json").read_text() == before


def test_a_dpg_ray_run_equals_the_local_dpg_run(address, tmp_path):
    """The second learner through the same cluster path: groups of LockstepDPG, one run folder."""
    dpg = [*ARGS, "--learner", "dpg"]
    assert train.main([*dpg, "--logdir", str(tmp_path / "local")]) == 0
    assert train.main([*dpg, *GROUPS, "--logdir", str(tmp_path / "ray"), "--ray", address]) == 0
    (local,), (run_dir,) = (tmp_path / "local").iterdir(), (tmp_path / "ray").iterdir()
    assert_same_results(local, run_dir)
    assert json.loads((run_dir / "config.json").read_text())["learner"] == "dpg"
    assert tensorboard_steps(run_dir, "action_seed0") == [20, 40, 60, 80, 100, 120]


def test_a_worker_killed_mid_run_restarts_from_its_checkpoint(address, reference, tmp_path):
    proc = cli(*ARGS, *GROUPS, "--logdir", str(tmp_path), "--ray", address)
    try:
        run_dir = wait_for(lambda: mid_run(tmp_path), proc)
        lock = run_dir / "groups" / "g000" / ".lock"
        (pid,) = wait_for(lambda: holders(lock), proc)
        os.kill(pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=TIMEOUT)
    finally:
        proc.kill()
    assert proc.returncode == 0, err[-3000:]
    assert_same_results(reference, run_dir)
    for name in ("variance_seed0", "param_seed0"):  # restarted from its checkpoint: no step twice or missing
        assert tensorboard_steps(run_dir, name) == [20, 40, 60, 80, 100, 120]
    # Tune saw the worker die and restarted the trial
    (error,) = (run_dir / "ray").glob("tune-1/*group=g000*/error.txt")
    assert "Failure # 1" in error.read_text() and "actor died" in error.read_text()


def test_resume_continues_a_stopped_ray_run(address, reference, tmp_path, capsys):
    proc = cli(*ARGS, *GROUPS, "--logdir", str(tmp_path), "--ray", address)
    try:
        run_dir = wait_for(lambda: mid_run(tmp_path), proc)
        proc.send_signal(signal.SIGKILL)  # the driver is gone; Ray ends its workers
        proc.wait(timeout=TIMEOUT)
    finally:
        proc.kill()
    assert not (run_dir / "results.json").exists()
    assert train.main(["--resume", str(run_dir), "--ray", address, "--no-progress"]) == 0
    assert_same_results(reference, run_dir)
    for name in ("variance_seed0", "param_seed0", "action_seed0"):
        assert tensorboard_steps(run_dir, name) == [20, 40, 60, 80, 100, 120]
    assert (run_dir / "ray" / "tune-2").is_dir()  # the second start of the run


def test_a_failing_group_stops_the_run_without_retries(address, tmp_path, capsys):
    argv = [*ARGS, "--alpha", "1e12", "--agents-per-worker", "3", "--logdir", str(tmp_path), "--ray", address]
    assert train.main(argv) == 3
    err = capsys.readouterr().err
    assert "group g000 (variance_seed0, param_seed0, action_seed0): TrainingError" in err
    assert "non-finite theta update" in err and "a resume would repeat it" in err
    (run_dir,) = tmp_path.iterdir()
    assert not (run_dir / "results.json").exists()
    assert list((run_dir / "groups" / "g000").glob("checkpoint_*.pt"))  # the state at the failed batch's start
    assert not list((run_dir / "ray").glob("tune-1/*/error.txt"))  # an error of the training is not retried


def test_a_sweep_of_open_choices_equals_one_local_run_per_choice(address, tmp_path, capsys):
    # variance, 2 seeds, alpha 0.1 and 0.05: 4 agents, groups of 2 never mix the choices
    base = [
        "--env",
        "lqr",
        "--explore",
        "variance",
        "--seeds",
        "2",
        "--batches",
        "3",
        "--task-option",
        "batch_length=20",
        "--p",
        "5",
        "--no-progress",
    ]
    assert (
        train.main(
            [
                *base,
                "--sweep",
                "alpha=0.1,0.05",
                "--agents-per-worker",
                "2",
                "--logdir",
                str(tmp_path / "ray"),
                "--ray",
                address,
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    (run_dir,) = (tmp_path / "ray").iterdir()
    got = results(run_dir)["agents"]
    assert [r["name"] for r in got] == [f"variance_alpha-{a}_seed{k}" for a in (0.1, 0.05) for k in (0, 1)]
    layout = json.loads((run_dir / "cluster.json").read_text())
    assert [{a["choices"][0][1] for a in g["agents"]} for g in layout["groups"]] == [{0.1}, {0.05}]
    assert "variance alpha=0.05" in out
    for alpha in (0.1, 0.05):
        assert train.main([*base, "--alpha", str(alpha), "--logdir", str(tmp_path / str(alpha))]) == 0
        (local,) = (tmp_path / str(alpha)).iterdir()
        for ref in results(local)["agents"]:
            (r,) = [r for r in got if r["name"] == f"variance_alpha-{alpha}_seed{ref['seed']}"]
            assert r["choices"] == {"alpha": alpha}
            np.testing.assert_allclose(r["theta"], ref["theta"], rtol=0, atol=1e-12)
            assert r["exploration_cost"] == pytest.approx(ref["exploration_cost"], rel=1e-12)
    # the two settings differ (the sweep really changes the setting), seed by seed
    assert not np.allclose(got[0]["theta"], got[2]["theta"])


def test_sweep_option_checks(capsys):
    assert train.parse_args(["--env", "lqr", "--ray", "--sweep", "saturation=norm,max", "--sweep", "alpha=0.1,0.05"])[
        1
    ].sweep == {"saturation": ("norm", "max"), "alpha": (0.1, 0.05)}
    for argv, msg in (
        (["--sweep", "saturation=norm"], "add --ray"),
        (["--ray", "--sweep", "sigma=0.1,0.2"], "'sigma' cannot be swept"),
        (["--ray", "--sweep", "saturation=norm,norm"], "more than once"),
        (["--ray", "--sweep", "saturation=norm,bogus"], "--sweep (saturation=bogus): --saturation"),
    ):
        with pytest.raises(SystemExit) as exc:
            train.parse_args(["--env", "lqr", *argv])
        assert exc.value.code == 2 and msg in capsys.readouterr().err
    agents = [AgentSpec("variance", 0, 0.1, choices=(("saturation", c),)) for c in ("norm", "norm", "max")]
    assert [len(g) for g in split_groups(agents, 3)] == [2, 1]  # a group never mixes choices
