"""train.py answers bad input, Ctrl-C and odd resumes with one line, and keeps what finished."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import train
from tests.cli_helpers import TINY, one_line_error, run_cli

ROOT = Path(__file__).resolve().parents[1]


def main_in_process(argv: list[str], capsys) -> tuple[int, str]:
    """train.main as the script runs it (SystemExit included): exit code and stderr."""
    try:
        code = train.main(argv)
    except SystemExit as exc:
        code = exc.code
    return code, capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--seed", "-1"], "--seed must be an integer in [0, 2**32 - 1]; got -1"),
        (["--sigma", "nan"], "--sigma must be finite numbers >= 0"),
        (["--beta-a", "inf"], "--beta-a must be a finite number"),
        (["--threads", "100000"], "--threads must be between 1 and"),
        (["--max-samples", "1000000000000"], "GiB of memory"),
        (["--seeds", "100000000"], "GiB of memory"),
    ],
)
def test_bad_flags_in_a_subprocess_give_one_line_exit_2_and_no_run_folder(argv, message, tmp_path):
    logdir = tmp_path / "runs"
    line = one_line_error(run_cli("--env", "lqr", *argv, "--logdir", str(logdir), "--no-progress"))
    assert line.startswith("train.py: error: ") and message in line, line
    assert not logdir.exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--seed", "-1"], "--seed must be an integer in [0, 2**32 - 1]; got -1"),
        (["--seed", str(2**32)], "--seed must be an integer in [0, 2**32 - 1]"),
        (["--seed", str(2**32 - 1), "--seeds", "2"], "exceeds 2**32 - 1"),
        (["--sigma", "nan"], "--sigma must be finite numbers >= 0"),
        (["--sigma", "inf"], "--sigma must be finite numbers >= 0"),
        (["--sigma", "0.1,0.1"], "--sigma lists 0.1 more than once"),
        (["--sigma", ","], "--sigma must be finite numbers >= 0"),
        (["--beta-a", "nan"], "--beta-a must be a finite number"),
        (["--beta-a", "inf"], "--beta-a must be a finite number"),
        (["--beta-a", "-1"], "--beta-a must be a finite number >= 0"),
        (["--omega", "nan"], "--omega must be a finite number"),
        (["--omega=-inf"], "--omega must be a finite number"),
        (["--alpha", "nan"], "--alpha must be a finite number"),
        (["--alpha", "inf"], "--alpha must be a finite number"),
        (["--alpha", "0"], "--alpha must be a finite number > 0"),
        (["--gn-regularisation", "nan"], "--gn-regularisation must be a finite number"),
        (["--task-option", "stage_cost_scale=Infinity"], "--env lqr: stage_cost_scale must be a finite number > 0"),
        (["--threads", "100000"], "--threads must be between 1 and"),
        (["--threads", "0"], "--threads must be between 1 and"),
        (["--max-samples", "1000000000000"], "GiB of memory"),
        (["--seeds", "100000000"], "GiB of memory"),
        (["--batches", "1000000000"], "GiB of memory"),
        (["--seeds", "1e8"], "argument --seeds: invalid int value: '1e8'"),
        (["--batches", "0"], "--batches must be an integer >= 1"),
        (["--exploitation-steps", "0"], "--exploitation-steps must be an integer >= 1"),
        (["--save-every", "0"], "--save-every must be an integer >= 1"),
        (["--p", "0"], "--p must be an integer >= 1"),
        (["--explore", "boltzmann"], "argument --explore: invalid choice"),
        (
            ["--env", "cartpole", "--task-option", "stage_cost_scale=0.5"],
            "unknown cartpole Config field(s) ['stage_cost_scale']",
        ),
        (["--task-option", "horizon=0"], "--env lqr: horizon must be a positive integer"),
        (["--task-option", "colour=1"], "--env lqr: unknown lqr Config field(s) ['colour']"),
        (["--task-option", "novalue"], "expected KEY=VALUE"),
        (["--env", "no_such_module_xyz:make"], "--env no_such_module_xyz:make: cannot import"),
        (["--env", "torch_mpcrl.envs:no_such_factory"], "has no function 'no_such_factory'"),
        (["--env", "torch_mpcrl.training:TrainOptions"], "is not a torch_mpcrl.Task: missing"),
    ],
)
def test_bad_flags_give_one_line_exit_2_and_no_run_folder(argv, message, tmp_path, capsys):
    logdir = tmp_path / "runs"
    argv = ["--env", "lqr", *argv] if "--env" not in argv else argv
    code, err = main_in_process([*argv, "--logdir", str(logdir), "--no-progress"], capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("train.py: error: ") and message in lines[0], lines[0]
    assert not logdir.exists()


@pytest.mark.parametrize(
    "suffix, text, message",
    [
        (".json", '{"seeds": 2, "colour": "red"}', "unknown setting 'colour'"),
        (".json", '{"seeds": "two"}', "--seeds must be an integer; got 'two'"),
        (".json", '{"alpha": 1e999}', "--alpha must be a finite number"),
        (".json", '{"explore": "boltzmann"}', "--explore must be one of 'none', 'action'"),
        (".yaml", "seeds: 2\n", "settings files are TOML (.toml) or JSON"),
        (".json", '{"seeds": 2,', "not valid JSON"),
        (".json", "[1, 2]", "must hold a table/object"),
        (".toml", "seeds = 0\n", "--seeds must be an integer >= 1"),
        (".toml", "sigma = [0.1, 0.1]\n", "--sigma lists 0.1 more than once"),
        (".toml", "[task]\nhorizon = -3\n", "--env lqr: horizon must be a positive integer"),
        (".toml", "seeds = \n", "not valid TOML"),
    ],
)
def test_bad_config_files_give_one_line(suffix, text, message, tmp_path, capsys):
    cfg = tmp_path / f"settings{suffix}"
    cfg.write_text(text)
    logdir = tmp_path / "runs"
    code, err = main_in_process(["--env", "lqr", "--config", str(cfg), "--logdir", str(logdir)], capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and message in lines[0], err
    assert not logdir.exists()


def test_a_missing_config_file_gives_one_line(tmp_path):
    line = one_line_error(run_cli("--config", str(tmp_path / "none.toml"), "--logdir", str(tmp_path / "r")))
    assert "cannot be read" in line and not (tmp_path / "r").exists()


def test_config_files_set_defaults_and_flags_win(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text(
        'env = "lqr"\nseeds = 3\nsigma = [0.05, 0.2]\nalpha = 1\nmax-samples = 100\n[task]\nstage_cost_scale = 0.5\n'
    )
    cli, args = train.parse_args(["--config", str(cfg), "--seeds", "2", "--logdir", str(tmp_path / "r")])
    assert (cli.env, args.seeds, args.sigma, args.alpha, args.max_samples) == ("lqr", 2, (0.05, 0.2), 1.0, 100)
    assert cli.task_options == {"stage_cost_scale": 0.5}
    assert train.make_task(cli).config.stage_cost_scale == 0.5
    js = tmp_path / "s.json"
    js.write_text(json.dumps({"env": "lqr", "task": {"horizon": 5}, "explore": "all"}))
    cli, args = train.parse_args(["--config", str(js), "--task-option", "horizon=7"])
    assert args.explore == "all" and cli.task_options == {"horizon": 7}
    assert not (tmp_path / "r").exists()


def test_a_config_sweep_table_merges_with_sweep_flags(tmp_path):
    pytest.importorskip("ray.tune")  # a sweep runs on Ray: --ray is checked for Ray Tune
    sw = tmp_path / "sweep.toml"  # a sweep table: option names with - or _, merged with --sweep flags
    sw.write_text('env = "lqr"\nray = ""\n[sweep]\nnoise-scale = ["absolute", "normalised"]\n')
    _, args = train.parse_args(["--config", str(sw), "--sweep", "alpha=0.1,0.05"])
    assert args.sweep == {"noise_scale": ("absolute", "normalised"), "alpha": (0.1, 0.05)}


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda c: c.update(colour="red"), "config.json has unknown key(s) ['colour']"),
        (lambda c: c.update(seeds=-3), "config.json: --seeds must be an integer >= 1; got -3"),
        (lambda c: c.update(alpha="fast"), "config.json: --alpha must be a number or null; got 'fast'"),
        (lambda c: c.update(sigma="nan"), "config.json: --sigma must be finite numbers >= 0"),
        (lambda c: c.pop("env"), "config.json has no 'env'"),
    ],
)
def test_a_hand_edited_config_json_gives_one_line(edit, message, finished_run, tmp_path, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(finished_run, run_dir)
    cfg = json.loads((run_dir / "config.json").read_text())
    edit(cfg)
    (run_dir / "config.json").write_text(json.dumps(cfg))
    before = _snapshot(run_dir)
    code, err = main_in_process(["--resume", str(run_dir), "--no-progress"], capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and message in lines[0], err
    assert _snapshot(run_dir) == before


def test_a_config_json_that_is_not_json_gives_one_line(finished_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(finished_run, run_dir)
    (run_dir / "config.json").write_text("{ half")
    assert "config.json is not readable JSON" in one_line_error(run_cli("--resume", str(run_dir)))


def _snapshot(run_dir: Path) -> dict:
    return {p.relative_to(run_dir): (p.stat().st_size, p.stat().st_mtime_ns) for p in run_dir.rglob("*")}


def test_resuming_a_finished_run_says_so_and_changes_nothing(finished_run):
    before = _snapshot(finished_run)
    proc = run_cli("--resume", str(finished_run), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert "has already finished; nothing was changed" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert _snapshot(finished_run) == before  # no rewritten results, no new TensorBoard event file


def _make_read_only(path: Path):
    """Make a folder unwritable for this user: chmod for a user, the immutable flag for root; the undo."""
    if os.geteuid() != 0:
        path.chmod(0o555)
        return lambda: path.chmod(0o755)
    if shutil.which("chattr") is None or subprocess.run(["chattr", "+i", str(path)]).returncode != 0:
        pytest.skip("root writes into read-only folders and chattr +i is not available here")
    return lambda: subprocess.run(["chattr", "-i", str(path)], check=True)


def test_resume_of_a_read_only_folder_gives_one_line(finished_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(finished_run, run_dir)
    (run_dir / "results.json").unlink()  # unfinished: resuming has to write
    before = _snapshot(run_dir)
    undo = _make_read_only(run_dir)
    try:
        line = one_line_error(run_cli("--resume", str(run_dir)))
    finally:
        undo()
    assert "the folder is not writable" in line
    assert _snapshot(run_dir) == before


def test_resume_of_a_folder_it_cannot_write_gives_one_line(finished_run, tmp_path, monkeypatch, capsys):
    """The same check as above, in-process, for machines where the tests run as root."""
    run_dir = tmp_path / "run"
    shutil.copytree(finished_run, run_dir)
    (run_dir / "results.json").unlink()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if Path(p) == run_dir else real(p, mode, **kw))
    before = _snapshot(run_dir)
    assert train.main(["--resume", str(run_dir), "--no-progress"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and "the folder is not writable" in err[0]
    assert _snapshot(run_dir) == before


def test_ctrl_c_during_start_up_gives_one_line_and_no_run_folder(tmp_path):
    logdir = tmp_path / "runs"
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "train.py"), *TINY, "--logdir", str(logdir)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(0.7)  # importing torch takes longer than this
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines == ["train.py: interrupted during start-up; nothing was written"], err
    assert not logdir.exists() or not list(logdir.iterdir())


def test_ctrl_c_in_the_exploitation_run_keeps_the_training_and_resume_finishes(
    finished_run, tmp_path, monkeypatch, capsys
):
    from torch_mpcrl.training import LockstepQLearning

    real = LockstepQLearning.exploit

    def interrupted(self, steps):
        raise KeyboardInterrupt

    monkeypatch.setattr(LockstepQLearning, "exploit", interrupted)
    assert train.main([*TINY, "--logdir", str(tmp_path)]) == 130
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and "interrupted during the final exploitation run" in err[0] and "--resume" in err[0]
    (run_dir,) = tmp_path.iterdir()
    partial = json.loads((run_dir / "results.json").read_text())
    reference = json.loads((finished_run / "results.json").read_text())
    assert partial["complete"] is False
    assert [a["exploration_cost"] for a in partial["agents"]] == pytest.approx(
        [a["exploration_cost"] for a in reference["agents"]], abs=1e-12, rel=0
    )
    assert all(a["exploitation_cost"] is None for a in partial["agents"])

    monkeypatch.setattr(LockstepQLearning, "exploit", real)
    assert train.main(["--resume", str(run_dir), "--no-progress"]) == 0
    done = json.loads((run_dir / "results.json").read_text())
    assert done["complete"] is True
    for a, b in zip(done["agents"], reference["agents"]):
        assert a["name"] == b["name"] and a["theta"] == pytest.approx(b["theta"], abs=1e-12, rel=0)
        assert a["exploitation_cost"] == pytest.approx(b["exploitation_cost"], abs=1e-12, rel=0)


def test_a_non_finite_update_gives_no_resume_advice(tmp_path, monkeypatch, capsys):
    import torch

    from torch_mpcrl.training.steps import StepSolves

    real = StepSolves.values
    calls = {"n": 0}

    def poisoned(self, *args):  # the gradient of Q at step 150 non-finite (the task's outputs are fine)
        calls["n"] += 1
        *out, grad_q = real(self, *args)
        return (*out, grad_q * torch.nan if calls["n"] == 150 else grad_q)

    monkeypatch.setattr(StepSolves, "values", poisoned)
    assert train.main([*TINY, "--logdir", str(tmp_path)]) == 3
    err = capsys.readouterr().err
    assert "non-finite theta update" in err and "would repeat the same non-finite update" in err
    assert "--resume" not in err and "Traceback" not in err
