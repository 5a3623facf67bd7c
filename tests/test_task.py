"""The Task protocol, TaskDefaults and check_task."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import pytest
import torch

import torch_mpcrl
from torch_mpcrl import Task, TaskDefaults, check_task
from torch_mpcrl.envs import make


class _UserTask:
    """A minimal task written against the protocol: a scalar integrator, theta = [x_ref, V0]."""

    name = "integrator"
    gamma = 0.9
    continuing = True
    batch_length = 10
    defaults = TaskDefaults(total_batches=2, exploitation_steps=5, alpha=0.05, p_step=3)

    def __init__(self):
        def cost(theta):
            B = theta.shape[0]
            eye = torch.eye(2, dtype=theta.dtype).expand(B, 2, 2)
            ref = torch.cat([theta[:, :1], torch.zeros_like(theta[:, :1])], 1)
            return torch_mpcrl.QuadraticCost(eye, ref, eye[:, :1, :1], theta[:, :1], theta[:, 1])

        self.mpc = torch_mpcrl.MPC(
            [[1.0]], [[1.0]], horizon=4, cost=cost, theta0=[0.0, 0.0], gamma=0.9, u_min=[-1.0], u_max=[1.0]
        )
        self.action_low = torch.tensor([-1.0], dtype=torch.float64)
        self.action_high = torch.tensor([1.0], dtype=torch.float64)

    def initial_state(self, batch_size):
        return torch.ones(batch_size, 1, dtype=torch.float64)

    def step(self, state, action):
        return state + action

    def stage_cost(self, state, action):
        return (state[:, 0] - 0.5) ** 2 + 0.1 * action[:, 0] ** 2

    def theta_bounds(self):
        return torch.tensor([-1.0, -1.0], dtype=torch.float64), torch.tensor([1.0, 1.0], dtype=torch.float64)

    def state_bounds(self):
        return torch.tensor([-2.0], dtype=torch.float64), torch.tensor([2.0], dtype=torch.float64)


@pytest.mark.parametrize("name", ["lqr", "cartpole"])
def test_builtin_tasks_implement_the_protocol(name):
    task = make(name)
    assert isinstance(task, Task)
    check_task(task)
    cfg = task.config
    d = task.defaults
    assert (d.alpha, d.p_step, d.total_batches, d.q_update) == (cfg.alpha, cfg.p_step, cfg.total_batches, cfg.q_update)
    assert (d.action_noise_std, d.parameter_noise_std) == (cfg.action_noise_std, cfg.parameter_noise_std)


def test_a_user_task_passes():
    task = _UserTask()
    assert isinstance(task, Task)
    check_task(task)


def test_check_task_names_every_missing_and_ill_typed_member():
    class Partial:
        name = 7
        gamma = 0.9
        continuing = "yes"

        def step(self, s, a):
            return s

    with pytest.raises(TypeError) as info:
        check_task(Partial())
    msg = str(info.value)
    assert msg.startswith("Partial is not a torch_mpcrl.Task: missing ")
    for member in (
        "batch_length",
        "action_low",
        "action_high",
        "defaults",
        "mpc",
        "initial_state()",
        "stage_cost()",
        "theta_bounds()",
        "state_bounds()",
    ):
        assert member in msg, member
    assert "step()" not in msg.replace("stage_cost()", "")
    assert "name must be a str, got int" in msg and "continuing must be a bool, got str" in msg
    assert not isinstance(Partial(), Task)


def test_check_task_rejects_an_mpc_that_is_not_ours():
    task = _UserTask()
    task.mpc = torch.nn.Linear(1, 1)
    with pytest.raises(TypeError, match="mpc must be a torch_mpcrl.MPC, got Linear"):
        check_task(task)


@pytest.mark.parametrize(
    "patch, message",
    [
        (lambda t: setattr(t, "gamma", 1.5), "gamma must lie in (0, 1]"),
        (lambda t: setattr(t, "batch_length", 1), "batch_length must be >= 2"),
        (lambda t: setattr(t, "action_low", torch.zeros(2)), "action_low must have shape (1,)"),
        (
            lambda t: setattr(t, "theta_bounds", lambda: (torch.zeros(3), torch.ones(3))),
            "theta_bounds()[0] must return shape (2,), got (3,)",
        ),
        (lambda t: setattr(t, "state_bounds", lambda: (torch.ones(1), torch.zeros(1))), "low < high"),
        (
            lambda t: setattr(t, "initial_state", lambda b: torch.zeros(b, 3)),
            "initial_state(2) must return shape (2, 1)",
        ),
        (lambda t: setattr(t, "stage_cost", lambda s, a: s), "stage_cost(state, action) must return shape (2,)"),
        (lambda t: setattr(t, "step", lambda s, a: [s]), "step(state, action) must return a torch.Tensor, got list"),
    ],
)
def test_check_task_reports_bad_values_and_shapes(patch, message):
    task = _UserTask()
    patch(task)
    with pytest.raises(ValueError) as info:
        check_task(task)
    assert message in str(info.value)


@pytest.mark.parametrize(
    "field, value",
    [
        ("alpha", 0.0),
        ("alpha", float("nan")),
        ("p_step", 0),
        ("total_batches", 1.5),
        ("action_noise_std", -1.0),
        ("parameter_noise_std", float("inf")),
        ("q_update", "episode"),
        ("idw_max_points", True),
    ],
)
def test_task_defaults_reject_bad_values(field, value):
    with pytest.raises(ValueError, match=f"TaskDefaults.{field}"):
        TaskDefaults(**{field: value})


def test_task_defaults_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        TaskDefaults().alpha = 1.0


def test_envs_make_works_after_import_torch_mpcrl():
    code = "import torch_mpcrl; t = torch_mpcrl.envs.make('lqr'); print(t.name, t.defaults.total_batches)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["lqr", "25"]


def test_docstring_examples():
    import doctest

    import torch_mpcrl.task

    result = doctest.testmod(torch_mpcrl.task, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


def test_p_must_fit_the_batch_when_training():
    from torch_mpcrl.training import OptionsError, TrainOptions

    task = _UserTask()
    task.batch_length = 3  # defaults.p_step = 3 no longer fits; an explicit p does
    with pytest.raises(OptionsError) as err:
        TrainOptions().check(task)
    assert err.value.problems == ["{p} must satisfy 1 <= p < batch length 3; got 3"]
    assert str(err.value) == "p must satisfy 1 <= p < batch length 3; got 3"
    TrainOptions(p=2).check(task)
