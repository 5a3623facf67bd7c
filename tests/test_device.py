"""The device option (issue 22, item 7): where the device is chosen, and the clear errors around it.

This machine and CI have no GPU, so what runs here is the CPU and the refusals: a device torch
cannot use, an input on another device than the MPC, a checkpoint of another device. The solves
on a GPU are the same torch code (the CPU-only parts, DAQP and the compiled host kernels, are
chosen only on the CPU).
"""

from __future__ import annotations

import pytest
import torch

import torch_mpcrl
from tests.cli_helpers import TINY, one_line_error, run_cli
from torch_mpcrl.training import LockstepQLearning
from torch_mpcrl.training.agents import agent_specs
from torch_mpcrl.training.options import OptionsError, TrainOptions

no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="the refusal of CUDA needs a machine without it")


@no_cuda
def test_cuda_without_cuda_is_one_options_error_naming_device():
    task = torch_mpcrl.envs.make("lqr")
    with pytest.raises(OptionsError, match=r"device 'cuda:0': CUDA is not available"):
        TrainOptions(device="cuda:0").check(task)


@pytest.mark.parametrize("device", ["x y", "CUDA", "cuda:first"])
def test_a_device_that_is_no_device_name_is_refused_without_a_task(device):
    with pytest.raises(OptionsError, match="device must name a torch device"):
        TrainOptions(device=device)


def test_the_meta_device_is_refused():
    with pytest.raises(OptionsError, match="'meta' holds no data"):
        TrainOptions(device="meta").check(torch_mpcrl.envs.make("lqr"))


@no_cuda
def test_train_py_device_cuda_exits_2_naming_the_flag():
    line = one_line_error(run_cli(*TINY, "--device", "cuda"))
    assert "--device 'cuda': CUDA is not available" in line


def test_train_on_the_cpu_by_name_equals_the_default(tmp_path):
    runs = [
        torch_mpcrl.train(
            torch_mpcrl.envs.make("lqr"), explore="param", batches=2, progress=False, logdir=tmp_path / d, **kw
        )
        for d, kw in (("default", {}), ("cpu", {"device": "cpu"}))
    ]
    a, b = (r.trainer.theta_tilde for r in runs)
    assert a.device.type == b.device.type == "cpu"
    assert torch.equal(a, b)
    assert not torch.equal(a, runs[0].trainer.mpc.theta.detach().expand_as(a))  # it trained


@pytest.mark.parametrize("what", ["state", "action", "theta"])
def test_an_input_on_another_device_than_the_mpc_names_both_devices(what):
    mpc = torch_mpcrl.envs.make("lqr").mpc
    n, m = mpc.n_state, mpc.n_action
    f64 = {"dtype": torch.float64}
    inputs = {"state": torch.zeros(2, n, **f64), "action": torch.zeros(2, m, **f64)}
    inputs["theta"] = mpc.theta.detach().expand(2, -1)
    inputs[what] = torch.zeros_like(inputs[what], device="meta")
    with pytest.raises(ValueError, match=rf"{what} is on meta, the MPC on cpu: .*mpc\.to\('meta'\)"):
        mpc(inputs["state"], inputs["action"], theta=inputs["theta"])


def test_a_fixed_theta_solve_refuses_a_state_on_another_device():
    mpc = torch_mpcrl.envs.make("lqr").mpc
    at = mpc.at(mpc.theta.detach().expand(2, -1))
    with pytest.raises(ValueError, match="state is on meta, the MPC on cpu"):
        at.solve(torch.zeros(2, mpc.n_state, dtype=torch.float64, device="meta"))


def test_make_with_a_device_says_where_the_device_is_chosen():
    with pytest.raises(ValueError, match=r"train\(task, device=\.\.\.\)"):
        torch_mpcrl.envs.make("lqr", device="cuda")


def test_a_checkpoint_of_another_device_kind_is_refused():
    task = torch_mpcrl.envs.make("lqr")
    trainer = LockstepQLearning(task, agent_specs(task, TrainOptions(explore="param")), alpha=1e-3, batch_length=5, p=2)
    sd = trainer.state_dict()
    assert sd["device"] == "cpu"
    trainer.load_state_dict(sd)  # its own kind: fine
    with pytest.raises(ValueError, match="trained on cuda and this trainer is on cpu"):
        trainer.load_state_dict({**sd, "device": "cuda"})
