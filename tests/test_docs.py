"""The examples in the public docstrings run and print what they say."""

import doctest

import pytest

import torch_mpcrl.envs
import torch_mpcrl.mpc
import torch_mpcrl.qp


@pytest.mark.parametrize("module", [torch_mpcrl.mpc, torch_mpcrl.qp, torch_mpcrl.envs])
def test_docstring_examples(module):
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
