"""Sharp edges of the training side: resume with flags, a reused task, figures' x-axis, messages and exit codes,
the GLIE decay, and faults (damaged checkpoints, two processes in one run folder, bad task outputs)."""

from __future__ import annotations

import fcntl
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import torch_mpcrl

ROOT = Path(torch_mpcrl.__file__).resolve().parents[1]  # the repository of the torch_mpcrl under test
from tests.cli_helpers import TINY, one_line_error, run_cli  # noqa: E402  (finished_run: tests/conftest.py)


def unfinished(finished_run: Path, tmp_path: Path) -> Path:
    """A copy of the finished run without its results: a run to be continued from its checkpoints."""
    run_dir = tmp_path / finished_run.name
    shutil.copytree(finished_run, run_dir)
    (run_dir / "results.json").unlink()
    return run_dir


def thetas(run_dir: Path) -> list:
    return [a["theta"] for a in json.loads((run_dir / "results.json").read_text())["agents"]]


# ----------------------------------------------------------------------------- 1. --resume with flags
@pytest.mark.parametrize("finished", [False, True])
def test_resume_refuses_a_conflicting_env_in_one_line(finished, finished_run, tmp_path):
    run_dir = finished_run if finished else unfinished(finished_run, tmp_path)
    line = one_line_error(run_cli("--resume", str(run_dir), "--env", "cartpole", "--explore", "variance"))
    assert line.startswith("train.py: error: ") and "--env cartpole" in line and "'lqr'" in line, line
    if not finished:
        assert not (run_dir / "results.json").exists()


def test_resume_accepts_flags_equal_to_the_runs_and_how_to_run_flags(finished_run, tmp_path):
    proc = run_cli("--resume", str(finished_run), "--env", "lqr", "--explore", "param", "--progress", "--threads", "1")
    assert proc.returncode == 0 and "already finished" in proc.stderr, proc.stderr
    run_dir = unfinished(finished_run, tmp_path)
    proc = run_cli("--resume", str(run_dir), "--env", "lqr", "--no-progress", "--threads", "1")
    assert proc.returncode == 0, proc.stderr
    assert thetas(run_dir) == thetas(finished_run)


# ----------------------------------------------------------------------------- 2. a reused task
def test_training_twice_on_one_gymnasium_task_object_gives_the_same_theta(tmp_path):
    from test_gym import _ends_task

    task = _ends_task(
        n=2,
        batch_length=8,
        defaults=torch_mpcrl.TaskDefaults(total_batches=2, exploitation_steps=4, p_step=3, alpha=0.05),
    )
    first = torch_mpcrl.train(task, explore="param", seeds=2, logdir=tmp_path / "a", progress=False)
    second = torch_mpcrl.train(task, explore="param", seeds=2, logdir=tmp_path / "b", progress=False)
    assert [r["theta"] for r in first.records] == [r["theta"] for r in second.records]
    assert [r["exploration_cost"] for r in first.records] == [r["exploration_cost"] for r in second.records]


def test_the_task_protocol_documents_reset_run():
    assert "reset_run()" in torch_mpcrl.Task.__doc__


# ----------------------------------------------------------------------------- 4. figures' x-axis
class _Writer:
    def add_figure(self, *args, **kwargs):
        pass


def _captured(monkeypatch, module):
    figs = {}
    real = module.trajectory_figure

    def capture(groups, title, *args, **kwargs):
        fig = real(groups, title, *args, **kwargs)
        figs[title.split(": ")[1].split(" ")[0]] = fig
        return fig

    monkeypatch.setattr(module, "trajectory_figure", capture)
    return figs


def _last_x(fig) -> float:
    return max(float(line.get_xdata()[-1]) for ax in fig.axes for line in ax.get_lines())


def test_the_exploration_figure_is_plotted_against_the_true_step(tmp_path, monkeypatch):
    """A 300,000-step run is thinned for the figure; its x-axis still ends near step 300,000."""
    from types import SimpleNamespace

    from torch_mpcrl.training import logs, results

    T, n, m = 300_000, 2, 1
    explo_s, explo_a = torch.zeros(2, T, n), torch.zeros(2, T, m)
    ex_s, ex_a = torch.zeros(2, 21, n), torch.zeros(2, 20, m)
    trainer = SimpleNamespace(
        mpc=SimpleNamespace(n_state=n, n_action=m),
        global_step=T,
        agents=[SimpleNamespace(name=f"variance_seed{i}", explore="variance", sigma=0.1) for i in range(2)],
    )
    task = SimpleNamespace(name="demo")
    figs = _captured(monkeypatch, results)
    logs.figures(tmp_path, {"variance_seed0": _Writer()}, trainer, task, explo_s, explo_a, ex_s, ex_a)
    assert T * 0.99 <= _last_x(figs["exploration"]) < T
    assert _last_x(figs["exploitation"]) == 20  # not thinned: one point per step

    figs = _captured(monkeypatch, results)
    records = [dict(explore="variance", sigma=0.1), dict(explore="variance", sigma=0.1)]
    figs_returned = results.run_figures(
        tmp_path,
        task,
        records,
        dict(
            exploration_states=explo_s.numpy(),
            exploration_actions=explo_a.numpy(),
            exploitation_states=ex_s.numpy(),
            exploitation_actions=ex_a.numpy(),
        ),
    )
    assert T * 0.99 <= _last_x(figs["exploration"]) < T and set(figs_returned) == {"exploration", "exploitation"}


# ----------------------------------------------------------------------------- 5. messages and exit codes
def test_a_logdir_that_cannot_be_made_exits_2_naming_logdir():
    line = one_line_error(run_cli(*TINY, "--logdir", "/proc/forbidden"))
    assert line.startswith("train.py: error: --logdir /proc/forbidden"), line


@pytest.mark.parametrize(
    "option, name", [("horizon=abc", "horizon"), ("state_ref=abc", "state_ref"), ("learn_model=3", "learn_model")]
)
def test_a_task_option_of_the_wrong_kind_is_named(option, name, tmp_path):
    line = one_line_error(run_cli(*TINY, "--task-option", option, "--logdir", str(tmp_path)))
    assert f"--env lqr: {name} must be" in line, line
    assert not list(tmp_path.iterdir())


def test_a_typo_in_a_config_files_task_table_names_the_file(tmp_path):
    config = tmp_path / "settings.toml"
    config.write_text("[task]\nhorizn = 3\n")
    line = one_line_error(run_cli(*TINY, "--config", str(config), "--logdir", str(tmp_path / "runs")))
    assert "horizn" in line and str(config) in line, line


def test_a_next_step_vector_env_is_refused_with_how_to_make_a_same_step_one():
    import gymnasium

    from torch_mpcrl.envs import from_gymnasium, make

    lqr = make("lqr")
    with pytest.raises(ValueError) as info:
        from_gymnasium(
            gymnasium.make_vec("torch_mpcrl/LQR-v0", num_envs=2),
            lqr.mpc,
            batch_length=5,
            theta_bounds=lqr.theta_bounds(),
            state_bounds=lqr.state_bounds(),
        )
    message = str(info.value)
    assert "gymnasium.make_vec(" in message and "NEXT_STEP" in message
    assert "vector_kwargs={'autoreset_mode': gymnasium.vector.AutoresetMode.SAME_STEP}" in message
    page = (ROOT / "docs" / "how-to" / "gymnasium-env.md").read_text()
    assert 'vector_kwargs={"autoreset_mode": gymnasium.vector.AutoresetMode.SAME_STEP}' in page


# ----------------------------------------------------------------------------- 9. GLIE decay
def test_the_glie_decay_follows_beta_a_exp_minus_omega_k(tmp_path):
    """variance-nograd perturbs by beta zeta_p / 2 with the same normals whatever beta: the ratio of the
    perturbation norms of two runs is beta_a exp(-omega k), k the global step at the batch start."""

    def norms(**glie):
        out = []
        torch_mpcrl.train(
            torch_mpcrl.envs.make("lqr"),
            explore="variance-nograd",
            seeds=1,
            batches=3,
            progress=False,
            logdir=tmp_path / str(glie),
            on_batch=lambda trainer, log, run_dir: out.append(log.perturbation_norm.item()),
            **glie,
        )
        return out

    plain, decayed = norms(), norms(beta_a=0.5, omega=1e-3)
    ratios = [d / p for d, p in zip(decayed, plain)]
    assert ratios == pytest.approx([0.5 * math.exp(-1e-3 * k) for k in (0, 200, 400)], rel=1e-12)


# ----------------------------------------------------------------------------- 11. faults
def _flip_a_bit_of_theta(ckpt: Path) -> None:
    """Flip the lowest mantissa bit of theta_tilde's first entry in the file's tensor data (the zip stays valid)."""
    theta = torch.load(ckpt, weights_only=False)["trainer"]["theta_tilde"]
    data = bytearray(ckpt.read_bytes())
    where = data.find(theta.contiguous().numpy().tobytes())
    assert where >= 0
    data[where] ^= 1
    ckpt.write_bytes(bytes(data))
    changed = torch.load(ckpt, weights_only=False)["trainer"]["theta_tilde"]
    assert not torch.equal(changed, theta)  # it loads, with another theta


def test_a_flipped_bit_in_a_checkpoint_is_refused_and_the_previous_one_taken(finished_run, tmp_path):
    run_dir = unfinished(finished_run, tmp_path)
    old, new = sorted(run_dir.glob("checkpoint_*.pt"))
    _flip_a_bit_of_theta(new)
    proc = run_cli("--resume", str(run_dir), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    warnings = [ln for ln in proc.stderr.splitlines() if "warning" in ln]
    assert len(warnings) == 1 and new.name in warnings[0] and old.name in warnings[0], proc.stderr
    assert thetas(run_dir) == thetas(finished_run)  # retrained from step 0: the same result


def test_when_every_checkpoint_is_truncated_the_error_advises_no_delete(finished_run, tmp_path):
    run_dir = unfinished(finished_run, tmp_path)
    for ckpt in run_dir.glob("checkpoint_*.pt"):
        ckpt.write_bytes(ckpt.read_bytes()[:100])
    line = one_line_error(run_cli("--resume", str(run_dir), "--no-progress"))
    assert "unreadable" in line and "delete" not in line and "start a new run" in line, line


def test_a_resume_without_a_checkpoint_says_it_starts_from_step_0_and_drops_old_events(finished_run, tmp_path):
    run_dir = unfinished(finished_run, tmp_path)
    for ckpt in run_dir.glob("checkpoint_*.pt*"):
        ckpt.unlink()
    before = {p.name for p in run_dir.glob("*/events.out.tfevents.*")}
    assert before
    proc = run_cli("--resume", str(run_dir), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    warnings = [ln for ln in proc.stderr.splitlines() if "warning" in ln]
    assert len(warnings) == 1 and "step 0" in warnings[0], proc.stderr
    assert not before & {p.name for p in run_dir.glob("*/events.out.tfevents.*")}  # the first attempt's are gone
    assert thetas(run_dir) == thetas(finished_run)


def test_a_second_process_in_a_run_folder_is_refused_and_a_stale_lock_taken_over(finished_run, tmp_path):
    run_dir = unfinished(finished_run, tmp_path)
    with open(run_dir / ".lock", "a+") as f:  # as a process training in the folder holds it
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        f.truncate(0)
        f.write(f"{os.getpid()}\n")
        f.flush()
        line = one_line_error(run_cli("--resume", str(run_dir), "--no-progress"))
        assert f"another process (pid {os.getpid()})" in line, line
        fcntl.flock(f, fcntl.LOCK_UN)
    assert not (run_dir / "results.json").exists()
    # the lock file of a process that died (no flock held) is taken over
    proc = run_cli("--resume", str(run_dir), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert thetas(run_dir) == thetas(finished_run)


class _BadSteps:
    """The LQR task whose step() goes wrong (``bad(state)``) once armed, 50 steps into batch 2."""

    def __init__(self, bad):
        self._task, self._bad, self.calls, self.armed_at = torch_mpcrl.envs.make("lqr"), bad, 0, None

    def __getattr__(self, name):
        return getattr(self._task, name)

    def step(self, state, action):
        self.calls += 1
        s = self._task.step(state, action)
        return self._bad(s) if self.armed_at is not None and self.calls > self.armed_at else s


@pytest.mark.parametrize(
    "bad, what",
    [
        (lambda s: s * float("nan"), "step(s, a) returned a non-finite value"),
        (lambda s: s[:, :1], "step(s, a) returned shape (1, 1), expected (1, 2)"),
    ],
)
def test_a_bad_value_from_the_tasks_step_is_named_and_leaves_the_batch_start_checkpoint(bad, what, tmp_path):
    task = _BadSteps(bad)

    def arm(trainer, log, run_dir):
        task.armed_at = task.calls + 50

    with pytest.raises(torch_mpcrl.training.TrainingError) as info:
        torch_mpcrl.train(task, explore="param", seeds=1, batches=3, progress=False, logdir=tmp_path, on_batch=arm)
    message = str(info.value)
    assert message.startswith("step 250 (batch 1): task 'lqr': ") and what in message, message
    assert "MPC solve failed" not in message
    (run_dir,) = tmp_path.iterdir()
    newest = sorted(run_dir.glob("checkpoint_*.pt"))[-1]
    assert torch.load(newest, weights_only=False)["trainer"]["global_step"] == 200


def test_a_non_finite_stage_cost_is_the_tasks_fault_with_resume_advice(tmp_path, monkeypatch, capsys):
    import train
    from torch_mpcrl.envs.lqr import LQR

    real = LQR.stage_cost
    calls = {"n": 0}

    def poisoned(self, s, a):
        calls["n"] += 1  # call 1 is check_task's probe: call 150 is step 148
        out = real(self, s, a)
        return out * torch.nan if calls["n"] == 150 else out

    monkeypatch.setattr(LQR, "stage_cost", poisoned)
    assert train.main([*TINY, "--logdir", str(tmp_path)]) == 3
    err = capsys.readouterr().err
    assert "step 148 (batch 0): task 'lqr': stage_cost(s, a) returned a non-finite value for ['param_seed0']" in err
    assert "once the cause is fixed" in err and "--resume" in err and "Traceback" not in err


# ----------------------------------------------------------------------------- item 5 and 11, the MPC's checks
def _lqr_mpc(**overrides):
    task = torch_mpcrl.envs.make("lqr")
    A, B = task.prediction_model()
    kw = dict(A=A, B=B, horizon=task.mpc.horizon, cost=task.cost, theta0=task.theta0, gamma=task.gamma)
    kw.update(overrides)
    return task, kw


def test_a_one_dimensional_state_of_the_wrong_size_is_reported_as_given():
    mpc = torch_mpcrl.envs.make("lqr").mpc
    with pytest.raises(ValueError, match=r"state must have shape \(B, 2\) or \(2,\); got \(3,\)"):
        mpc.value(torch.zeros(3, dtype=torch.float64))


def test_a_model_with_nan_is_refused_when_the_mpc_is_made():
    task, kw = _lqr_mpc()
    A = kw["A"].copy()
    A[0, 1] = math.nan
    with pytest.raises(ValueError, match="A of the prediction model must be finite"):
        torch_mpcrl.MPC(**{**kw, "A": A})


def test_a_non_symmetric_terminal_weight_is_refused():
    task, kw = _lqr_mpc()

    def cost(theta):
        qc = task.cost(theta)
        P = qc.terminal_weight.clone()
        P[:, 0, 1] += 0.5  # not symmetric any more
        return qc._replace(terminal_weight=P)

    mpc = torch_mpcrl.MPC(**{**kw, "cost": cost})
    with pytest.raises(ValueError, match="terminal_weight must be symmetric"):
        mpc.value(torch.zeros(1, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="terminal_weight must be symmetric"):
        mpc.at(mpc.theta.detach()[None])


def test_mpc_at_zero_rows_is_a_clear_error():
    mpc = torch_mpcrl.envs.make("lqr").mpc
    with pytest.raises(ValueError, match="theta must have at least one row"):
        mpc.at(mpc.theta.detach()[None][:0])


def test_a_read_only_logdir_is_refused_before_the_heavy_imports(tmp_path):
    """Root passes os.access on a read-only folder: the check tries a file there (chattr +i makes it immutable)."""
    folder = tmp_path / "ro"
    folder.mkdir()
    if os.geteuid() != 0:
        folder.chmod(0o555)
        undo = lambda: folder.chmod(0o755)  # noqa: E731
    elif shutil.which("chattr") and subprocess.run(["chattr", "+i", str(folder)]).returncode == 0:
        undo = lambda: subprocess.run(["chattr", "-i", str(folder)], check=True)  # noqa: E731
    else:
        pytest.skip("root writes into read-only folders and chattr +i is not available here")
    try:
        code = "import sys, train; sys.exit(train.main(sys.argv[1:]))"
        proc = subprocess.run(
            [sys.executable, "-X", "importtime", "-c", code, "--logdir", str(folder / "runs")],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
    finally:
        undo()
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("train.py:")]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr[-2000:]
    assert "--logdir" in lines[0] and "not a writable folder" in lines[0]
    assert not any(ln.rstrip().endswith("| torch") for ln in proc.stderr.splitlines())  # torch never imported
    assert list(folder.iterdir()) == []
