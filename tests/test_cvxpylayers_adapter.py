"""torch_mpcrl.qp._cvxpylayers: the one module that imports cvxpylayers' private names (the seam that
:mod:`torch_mpcrl.qp` documents for it; what a cvxpylayers release must provide)."""

from __future__ import annotations

import importlib
import sys

import pytest


def test_the_adapter_provides_what_the_layer_path_uses():
    from torch_mpcrl.qp import _cvxpylayers as adapter

    for name in adapter.__all__:
        assert getattr(adapter, name) is not None
    assert callable(adapter.flatten_and_batch_params) and callable(adapter.recover_results)
    assert hasattr(adapter.CustomLayerFunction, "apply")


def test_an_incompatible_cvxpylayers_fails_with_one_clear_import_error(monkeypatch):
    import cvxpylayers.torch.cvxpylayer as layer_module

    monkeypatch.delattr(layer_module, "_recover_results")
    monkeypatch.delitem(sys.modules, "torch_mpcrl.qp._cvxpylayers")
    with pytest.raises(ImportError, match=r"torch_mpcrl needs cvxpylayers==1\.2\.0 \(found .*\).*_recover_results"):
        importlib.import_module("torch_mpcrl.qp._cvxpylayers")
