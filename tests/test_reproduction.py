"""The paper's Table I protocol against its stored run (docs/runs/): a reproduction run, marked slow.

``python -m pytest -q -m slow`` runs it (about 2 minutes on one core): the LQR task, the three
explorers x 5 seeds, 25 batches of 200 steps, as ``python train.py --env lqr --explore all --seeds 5``.
The stored run was made by an earlier version of the code; this one agrees with it to ~1e-12
(solve order of the batched linear algebra), so the bound below is 1e-9 relative.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import torch_mpcrl

STORED = Path(__file__).resolve().parents[1] / "docs" / "runs" / "lqr-all-20261212-070055" / "results.json"


@pytest.mark.slow
def test_table_1_reproduces_the_stored_run(tmp_path):
    stored = json.loads(STORED.read_text())
    result = torch_mpcrl.train(torch_mpcrl.envs.make("lqr"), explore="all", seeds=5, logdir=tmp_path, progress=False)
    assert [r["name"] for r in result.records] == [r["name"] for r in stored["agents"]]
    for new, old in zip(result.records, stored["agents"]):
        assert new["exploration_cost"] == pytest.approx(old["exploration_cost"], rel=1e-9)
        assert new["exploitation_cost"] == pytest.approx(old["exploitation_cost"], rel=1e-9)
        assert new["theta"] == pytest.approx(old["theta"], rel=1e-9, abs=1e-12)
