"""
A/B timing of one ReMASTER update (16 windows of 25 steps, the paper's sizes, one thread) between
two source trees of this repository, e.g. a worktree of an earlier commit and the checkout::

    git worktree add /tmp/before <commit>
    python benchmarks/ab_update.py /tmp/before .  [--rounds 5] [--updates 200] [--lstm]

Each round runs every tree once, in turn, in its own process (``PYTHONPATH`` set to the tree), on
the same seeded model and buffer; the report gives each tree's median and minimum over the rounds
of its median update time, and their ratios (the minimum is the steadier read where the machine's
speed drifts between rounds). Pause other work on the machine while it runs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

#: Run in each tree's process: a seeded model with a filled buffer, then the median of timed updates
SNIPPET = r"""
import json, sys, time
import numpy as np, torch as th
th.set_num_threads(1)
from sb3_remaster import ReMASTER
updates, rnn_type, kernels = int(sys.argv[1]), sys.argv[2], {"auto": None, "off": False}[sys.argv[3]]
model = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", seed=0, learning_starts=10**9,
                 policy_kwargs=dict(rnn_type=rnn_type, cpu_kernels=kernels))
model.learn(total_timesteps=4000)
model.learning_starts = 0
times = []
for _ in range(updates + 20):
    start = time.perf_counter()
    model.train(gradient_steps=1, batch_size=model.batch_size)
    times.append(time.perf_counter() - start)
print(json.dumps(1e3 * float(np.median(times[20:]))))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("trees", nargs=2, help="two source trees: the baseline first")
    parser.add_argument("--rounds", type=int, default=5, help="rounds of one process per tree (default 5)")
    parser.add_argument("--updates", type=int, default=200, help="timed updates per process (default 200)")
    parser.add_argument("--lstm", action="store_true", help="the LSTM core instead of the MTSRNN")
    parser.add_argument("--pytorch", action="store_true", help="cpu_kernels=False (PyTorch throughout)")
    args = parser.parse_args()
    rnn_type, kernels = ("lstm" if args.lstm else "mtsrnn"), ("off" if args.pytorch else "auto")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    times: dict[str, list[float]] = {tree: [] for tree in args.trees}
    for _ in range(args.rounds):
        for tree in args.trees:
            out = subprocess.run(
                [sys.executable, "-c", SNIPPET, str(args.updates), rnn_type, kernels],
                env={**env, "PYTHONPATH": os.path.abspath(tree)},
                cwd=os.path.abspath(tree),
                capture_output=True,
                text=True,
                check=True,
            )
            times[tree].append(json.loads(out.stdout.strip().splitlines()[-1]))
    medians = {tree: sorted(values)[len(values) // 2] for tree, values in times.items()}
    base, new = args.trees
    for tree in args.trees:
        print(f"{tree}: median update {medians[tree]:.3f} ms (rounds: {', '.join(f'{t:.3f}' for t in times[tree])})")
    minima = {tree: min(values) for tree, values in times.items()}
    print(
        f"{new} / {base}: median {medians[new] / medians[base]:.3f}, minimum {minima[new] / minima[base]:.3f}"
        f"  ({rnn_type}, cpu_kernels={kernels})"
    )


if __name__ == "__main__":
    main()
