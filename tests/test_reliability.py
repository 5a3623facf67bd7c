"""Checkpoints and exact resume, solver faults, and bad input to train.py."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import train

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["--env", "lqr", "--explore", "all", "--seeds", "1", "--batches", "5", "--save-every", "1", "--no-progress"]


def cli(*argv, **kw):
    return subprocess.Popen(
        [sys.executable, str(ROOT / "train.py"), *argv],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def finish(*argv) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *argv], cwd=ROOT, capture_output=True, text=True, timeout=600
    )


def results(run_dir: Path) -> list[dict]:
    return json.loads((run_dir / "results.json").read_text())["agents"]


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    logdir = tmp_path_factory.mktemp("ref")
    proc = finish(*ARGS, "--logdir", str(logdir))
    assert proc.returncode == 0, proc.stderr
    (run_dir,) = logdir.iterdir()
    return run_dir


def kill_when(proc, run_dir_parent: Path, condition, timeout=300.0) -> None:
    start = time.time()
    while time.time() - start < timeout:
        dirs = list(run_dir_parent.iterdir())
        if dirs and condition(dirs[0]):
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            return
        if proc.poll() is not None:
            raise AssertionError(f"finished before the kill point: {proc.stderr.read()}")
        time.sleep(0.002)
    raise AssertionError("kill point not reached")


def n_ckpt(d: Path) -> int:
    return len([p for p in d.glob("checkpoint_*.pt") if int(p.stem.split("_")[1]) > 0])


@pytest.mark.parametrize("point", ["after_first_checkpoint", "mid_run", "during_checkpoint_write"])
def test_sigkill_then_resume_equals_an_uninterrupted_run(point, reference_run, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    proc = cli(*ARGS, "--logdir", str(tmp_path))
    conditions = {
        "after_first_checkpoint": lambda d: n_ckpt(d) >= 1,
        "mid_run": lambda d: n_ckpt(d) >= 2 and (d / "param_seed0").exists(),
        "during_checkpoint_write": lambda d: any(d.glob("*.pt.tmp")),
    }
    kill_when(proc, tmp_path, conditions[point])
    (run_dir,) = tmp_path.iterdir()
    for _ in range(5):  # resume until done (a resumed run could be killed again; here it is not)
        done = finish("--resume", str(run_dir), "--no-progress")
        assert done.returncode == 0, done.stderr
        if (run_dir / "results.json").exists():
            break
    ref, got = results(reference_run), results(run_dir)
    for a, b in zip(ref, got):
        assert (a["explore"], a["seed"]) == (b["explore"], b["seed"])
        assert a["theta"] == b["theta"]
        assert a["exploration_cost"] == b["exploration_cost"]
        assert a["exploitation_cost"] == b["exploitation_cost"]
    acc = EventAccumulator(str(run_dir / "variance_seed0"))
    acc.Reload()
    steps = [e.step for e in acc.Scalars("cost/batch")]
    assert steps == [200, 400, 600, 800, 1000], steps  # no duplicated or missing steps


def test_sigint_writes_a_checkpoint_and_stops(tmp_path):
    proc = cli(*ARGS, "--logdir", str(tmp_path))
    kill_when_ready = time.time()
    while not (list(tmp_path.iterdir()) and n_ckpt(next(tmp_path.iterdir())) >= 1):
        time.sleep(0.01)
        assert time.time() - kill_when_ready < 300
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "checkpoint written" in err and "--resume" in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("train.py: interrupted") and "Traceback" not in err, err


def test_truncated_checkpoint_gives_a_clear_error_and_keeps_the_previous(reference_run, tmp_path):
    run_dir = tmp_path / "run"
    subprocess.run(["cp", "-r", str(reference_run), str(run_dir)], check=True)
    (run_dir / "results.json").unlink()  # a run still to be continued (a finished one needs no checkpoint)
    ckpts = sorted(run_dir.glob("checkpoint_*.pt"))
    assert len(ckpts) == 2
    data = ckpts[-1].read_bytes()
    ckpts[-1].write_bytes(data[: len(data) // 3])
    proc = finish("--resume", str(run_dir), "--no-progress")
    assert proc.returncode == 2
    assert "unreadable" in proc.stderr and ckpts[-2].name in proc.stderr
    assert ckpts[-2].exists() and ckpts[-2].stat().st_size > 0
    torch.load(ckpts[-2], weights_only=False)  # the previous one is intact


@pytest.mark.parametrize("case", ["not_a_run", "other_configuration", "conflicting_flag"])
def test_bad_resume_folders_exit_with_code_2(case, reference_run, tmp_path):
    run_dir = tmp_path / "run"
    if case == "not_a_run":
        run_dir.mkdir()
        argv = ["--resume", str(run_dir)]
        message = "not a run folder"
    else:
        subprocess.run(["cp", "-r", str(reference_run), str(run_dir)], check=True)
        (run_dir / "results.json").unlink()  # a run still to be continued
        argv = ["--resume", str(run_dir)]
        message = "another configuration"
        if case == "other_configuration":
            cfg = json.loads((run_dir / "config.json").read_text())
            cfg["alpha"] = 0.5
            (run_dir / "config.json").write_text(json.dumps(cfg))
        else:
            argv += ["--sigma", "0.3"]
            message = "continues that run with its own configuration: --sigma 0.3 differs from the run's"
    proc = finish(*argv, "--no-progress")
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr


def test_injected_solver_failures_stop_cleanly(tmp_path, monkeypatch, capsys):
    """A persistent MPC failure in batch 2: exit 3, the batch rolled back, a checkpoint at its start."""
    from torch_mpcrl.mpc import MPC, FixedThetaMPC, MPCSolveError

    calls = {"n": 0}

    def failing(real):
        def call(self, *args, **kwargs):
            calls["n"] += 1
            if calls["n"] > 300:  # batch 1 (200 steps, one or two solves each) passes, batch 2 fails
                raise MPCSolveError([1], ["max_iter"], "MPC solve failed: injected")
            return real(self, *args, **kwargs)

        return call

    monkeypatch.setattr(FixedThetaMPC, "solve", failing(FixedThetaMPC.solve))  # the trainer's structured path
    monkeypatch.setattr(MPC, "q_value", failing(MPC.q_value))  # the layer path
    code = train.main(
        [
            "--env",
            "lqr",
            "--explore",
            "param",
            "--seeds",
            "2",
            "--batches",
            "3",
            "--logdir",
            str(tmp_path),
            "--no-progress",
        ]
    )
    err = capsys.readouterr().err
    assert code == 3, err
    (run_dir,) = tmp_path.iterdir()
    assert "MPC solve failed" in err and "param_seed1" in err and "s = [" in err and "step " in err
    assert "Traceback" not in err and "once the cause is fixed" in err
    ckpt = torch.load(sorted(run_dir.glob("checkpoint_*.pt"))[-1], weights_only=False)
    # the failed batch was rolled back: the checkpoint sits at the start of batch 2, theta finite
    assert ckpt["trainer"]["global_step"] == 200
    assert torch.isfinite(ckpt["trainer"]["theta_tilde"]).all()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir / "param_seed0"))
    acc.Reload()
    assert [e.step for e in acc.Scalars("cost/batch")] == [200]
    assert "solver/retries" in acc.Tags()["scalars"]
    assert os.path.exists(run_dir / "config.json") and not (run_dir / "results.json").exists()


def test_a_full_disk_at_a_checkpoint_does_not_cost_the_run(tmp_path, monkeypatch, capsys):
    real_save = torch.save
    calls = {"n": 0}

    def full_disk(obj, f, *a, **kw):
        calls["n"] += 1
        if calls["n"] == 3:  # the second periodic checkpoint
            f.write(b"partial")
            raise OSError(28, "No space left on device")
        return real_save(obj, f, *a, **kw)

    monkeypatch.setattr(torch, "save", full_disk)
    code = train.main(
        [
            "--env",
            "lqr",
            "--explore",
            "param",
            "--batches",
            "3",
            "--save-every",
            "1",
            "--logdir",
            str(tmp_path),
            "--no-progress",
        ]
    )
    assert code == 0
    assert "not written" in capsys.readouterr().err
    (run_dir,) = tmp_path.iterdir()
    assert (run_dir / "results.json").exists() and not list(run_dir.glob("*.tmp"))
    assert [p.name for p in sorted(run_dir.glob("checkpoint_*.pt"))] == [
        "checkpoint_00000200.pt",
        "checkpoint_00000600.pt",
    ]
