"""Train MPC-based Q-learning agents with the paper's explorers (Algorithm 1).

    python train.py --env cartpole --explore variance
    python train.py --env lqr --explore all --seeds 5      # Table I
    python train.py --env mypackage.mymodule:make_task      # your own Task
    python train.py --help                                  # every flag
    tensorboard --logdir runs

The command line over :func:`torch_mpcrl.train`: its flags are the fields of
``torch_mpcrl.TrainOptions`` (see ``torch_mpcrl/training/cli.py``).
"""

from __future__ import annotations

import os
import signal
import sys


def _interrupted_at_start_up(signum, frame):  # Ctrl-C while the imports load: one line, exit 130, nothing written
    os.write(2, b"train.py: interrupted during start-up; nothing was written\n")
    os._exit(130)  # at once: an import cut short can leave a module half-made and fail in another way


if __name__ == "__main__":
    signal.signal(signal.SIGINT, _interrupted_at_start_up)

from torch_mpcrl.training.cli import load_config, main, make_task, parse_args  # noqa: E402,F401

if __name__ == "__main__":
    # once torch and the package are imported, Ctrl-C is a KeyboardInterrupt (a run stops between batches)
    sys.exit(main(on_imported=lambda: signal.signal(signal.SIGINT, signal.default_int_handler)))
