"""The examples in the public docstrings run and print what they say."""

import doctest
import importlib
import pkgutil

import pytest

import torch_mpcrl.envs
import torch_mpcrl.mpc
import torch_mpcrl.qp


def _modules(package):
    """The package and every module in it (the examples live where the objects are defined)."""
    yield package
    for info in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
        yield importlib.import_module(info.name)


@pytest.mark.parametrize("package", [torch_mpcrl.mpc, torch_mpcrl.qp, torch_mpcrl.envs])
def test_docstring_examples(package):
    attempted = failed = 0
    for module in _modules(package):
        result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
        attempted, failed = attempted + result.attempted, failed + result.failed
    assert attempted > 0 and failed == 0


def test_the_public_classes_have_their_examples():
    """MPC and NativeQP carry runnable examples (not only some module of the package)."""
    for obj in (torch_mpcrl.mpc.MPC, torch_mpcrl.qp.NativeQP, torch_mpcrl.mpc.one_thread):
        (test,) = doctest.DocTestFinder(recurse=False).find(obj)
        assert test.examples, obj
