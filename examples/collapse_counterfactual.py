"""
What makes a ReMASTER agent collapse? A deterministic rerun of one run of the protocol, forked into
counterfactual branches just before a collapse.

Training is deterministic on the CPU (one torch thread): rerunning a run's command reproduces its
``episodes.csv`` row for row. This script reruns one with per-update diagnostics and, at
``--fork-at`` env steps, forks the process. Every child shares every random stream with the parent
(the env, the action noise, the neuronal noise, the replay sampling), so the branches differ only in
the one change each makes:

- ``replica``: no change (checks that the branches stay identical);
- ``skip``: the updates made between ``--skip LO HI`` env steps run as usual (same random draws)
  but their change to the weights and optimiser state is undone;
- ``NAME:KEY=VALUE[;KEY=VALUE]``: ReMASTER arguments read at every update (``LIVE_SETTINGS``) set
  from the fork on, e.g. ``rho1:rho_max=1`` (the importance ratio truncated at 1 instead of 16) or
  ``clip1:max_grad_norm=1``; or ``NAME:skip=LO-HI``, the updates of another window undone (a
  control for ``skip``).

``--branches`` lists them (default ``replica,skip,rho1:rho_max=1``).

The parent goes on unchanged to ``--episodes``. Output under ``--out``:

- ``run/``: the rerun's run folder (as ``python -m sb3_remaster.experiments run`` writes it);
- ``<branch>/diag_*.npy`` (``main`` for the parent): one row per update with the columns of
  ``COLUMNS``; ``<branch>/episodes.csv``: phase episode, env steps, length, return, success of each
  child's episodes (the parent's are in ``run/``).

Example (ReMASTER seed 4 collapsed at episode 3,786, 349,554 env steps)::

    python examples/collapse_counterfactual.py --seed 4 --episodes 3950 --fork-at 349300 \\
        --skip 349530 349542 --child-episodes 150 --out results/collapse/remaster_seed4

The instrumentation wraps methods of the installed package for this process only; it reads tensors
and never draws random numbers, so the rerun stays identical to the original run.
"""

from __future__ import annotations

import argparse
import copy
import os
import signal
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.logger import Logger

import sb3_remaster.experiments.runner as runner
from sb3_remaster.common.optim import RMSpropTF
from sb3_remaster.experiments.cli import main as experiments_main
from sb3_remaster.remaster.policies import ReMASTERPolicy
from sb3_remaster.remaster.remaster import ReMASTER

COLUMNS = (
    "timesteps",  # env steps at the update
    "critic_loss",
    "actor_loss",
    "rho_mean",
    "rho_max",  # over the live positions of the batch, after truncation
    "actor_target_offset_max",  # max |mean target - mean| = rho * delta_1 * |a - mu| / (2 sigma^2)
    "weighted_td_max_level_1",  # max |rho * delta_l|, the critic's target offset
    "weighted_td_max_level_2",
    "critic_grad_norm",
    "critic_step_norm",  # norm of the critic optimiser's change to the weights
    "actor_grad_norm",
    "actor_step_norm",
    "mean_saturated_fraction",  # replayed policy means with |mu| > 0.999
    "reward_max",
    "skipped",  # 1 where the branch undid the update
)
DEFAULT_BRANCHES = "replica,skip,rho1:rho_max=1"
#: ReMASTER arguments that are read at every update, so that setting them at the fork takes effect
LIVE_SETTINGS = ("rho_max", "max_grad_norm", "critic_loss_scale", "actor_loss_scale", "behaviour_std_eps")


def parse_branches(text: str) -> dict[str, dict[str, Any]]:
    """``replica,skip,rho1:rho_max=1`` -> {"replica": {}, "skip": {}, "rho1": {"rho_max": 1.0}};
    ``NAME:skip=LO-HI`` undoes the updates of its own window (a control for ``--skip``)."""
    branches: dict[str, dict[str, Any]] = {}
    for item in text.split(","):
        name, _, settings = item.partition(":")
        if name in branches or name in ("main", "run") or not name.isidentifier():
            raise argparse.ArgumentTypeError(f"branch names must be distinct identifiers other than main and run, got {name!r}")
        if not settings and name not in ("replica", "skip"):
            raise argparse.ArgumentTypeError(f"branch {name!r} needs settings (NAME:KEY=VALUE) or must be replica or skip")
        changes = {}
        for setting in filter(None, settings.split(";")):
            key, _, value = setting.partition("=")
            try:
                if key == "skip":
                    lo, hi = (int(bound) for bound in value.split("-"))
                    changes[key] = (lo, hi)
                elif key in LIVE_SETTINGS:
                    changes[key] = float(value)
                else:
                    raise argparse.ArgumentTypeError(
                        f"branch {name!r}: {key!r} is not one of skip, {', '.join(LIVE_SETTINGS)} (the ReMASTER "
                        "arguments read at every update)"
                    )
            except ValueError:
                raise argparse.ArgumentTypeError(f"branch {name!r}: bad value in {setting!r}") from None
        branches[name] = changes
    return branches


class Diagnostics:
    """Per-update records of one process (the parent or a branch), saved in chunks."""

    def __init__(self, out: Path, branch: str) -> None:
        self.records: list[list[float]] = []
        self.optimizer_steps: list[tuple[float, float]] = []
        self.children: dict[int, str] = {}  # pid -> branch, in the parent after the fork
        self.switch(out, branch)

    def switch(self, out: Path, branch: str) -> None:
        self.branch, self.dir = branch, out / branch
        self.dir.mkdir(parents=True, exist_ok=True)
        self.records.clear()

    def flush(self) -> None:
        if self.records:
            index = len(list(self.dir.glob("diag_*.npy")))
            np.save(self.dir / f"diag_{index:04d}.npy", np.array(self.records))
            self.records.clear()


def instrument(out: Path, fork_at: int, child_episodes: int, branches: dict[str, dict[str, Any]]) -> Diagnostics:
    diag = Diagnostics(out, "main")
    forked = [False]
    windows: list[tuple[int, int] | None] = [None]  # the window whose updates this process undoes
    child_episode_count = [0]
    heads, replay_passes, gradient_step, optimizer_step = (
        ReMASTERPolicy._heads,
        ReMASTER._replay_passes,
        ReMASTER._gradient_step,
        RMSpropTF.step,
    )

    def heads_keeping_outputs(self, level_outputs):
        values, means = heads(self, level_outputs)
        self._last_heads = (values, means)
        return values, means

    def replay_passes_keeping_outputs(self, data, noise, with_training_pass):
        targets, outputs = replay_passes(self, data, noise, with_training_pass)
        n_seq = data.mask.shape[1]
        values, means = self.policy._last_heads  # pass A (and B) of these targets
        self._last_targets = (targets, values[:, :-1, :n_seq], means[:-1, :n_seq])
        return targets, outputs

    def optimizer_step_measured(self, closure=None):
        params = [p for group in self.param_groups for p in group["params"]]
        grad_norm = float(th.sqrt(sum((p.grad**2).sum() for p in params if p.grad is not None)))
        before = [p.detach().clone() for p in params]
        result = optimizer_step(self, closure)
        step_norm = float(th.sqrt(sum(((p.detach() - b) ** 2).sum() for p, b in zip(params, before))))
        diag.optimizer_steps.append((grad_norm, step_norm))
        return result

    def fail(message: str) -> None:
        """End a branch that cannot go on, without touching the parent's files."""
        (diag.dir / "error.txt").write_text(message)
        diag.flush()
        os._exit(1)

    def child_log_episode(self, row):
        with open(diag.dir / "episodes.csv", "a") as file:
            file.write(f"{row['phase_episode']},{row['timesteps']},{row['steps']},{row['return']},{row['success']}\n")
        child_episode_count[0] += 1
        if child_episode_count[0] >= child_episodes:
            diag.flush()
            os._exit(0)

    def fork_branches(model: ReMASTER) -> None:
        diag.flush()
        for branch, changes in branches.items():
            pid = os.fork()
            if pid:
                diag.children[pid] = branch
            else:
                diag.switch(out, branch)
                # A branch writes only its own folder: no run files, checkpoints or TensorBoard, and
                # it leaves by os._exit (never through the runner's cleanup, which the parent owns)
                signal.signal(signal.SIGINT, signal.SIG_DFL)
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                runner.ERROR_FILE = str((diag.dir / "error.txt").resolve())
                runner.PROGRESS_FILE = str((diag.dir / "progress.json").resolve())
                for method in ("checkpoint", "_save_model", "_finish"):
                    setattr(runner._Run, method, lambda *args, **kwargs: fail(
                        f"the phase ended before --child-episodes ({child_episodes}) episodes of the branch"))
                runner.EpisodeLog.append = child_log_episode
                runner.EpisodeLog.sync = lambda self: None
                runner._Run.checkpoint_due = lambda self: False
                runner._Run.write_progress = lambda self, *args, **kwargs: None
                Logger.dump = lambda self, step=0: None
                for key, value in changes.items():
                    if key == "skip":
                        windows[0] = value
                    else:
                        setattr(model, key, value)
                model._check_arguments()
                return

    def gradient_step_guarded(self, data):
        if diag.branch == "main":
            return gradient_step_measured(self, data)
        try:
            return gradient_step_measured(self, data)
        except BaseException:
            fail(traceback.format_exc())

    def gradient_step_measured(self, data):
        if not forked[0] and self.num_timesteps >= fork_at:
            forked[0] = True
            fork_branches(self)
        diag.optimizer_steps.clear()
        window = windows[0]
        undo = window is not None and window[0] <= self.num_timesteps <= window[1]
        if undo:
            params = self.policy.trainable_parameters()
            saved = (
                [p.detach().clone() for p in params],
                copy.deepcopy(self.policy.critic_optimizer.state_dict()),
                copy.deepcopy(self.policy.actor_optimizer.state_dict()),
            )
        stats = gradient_step(self, data)
        if undo:
            with th.no_grad():
                for param, value in zip(params, saved[0]):
                    param.copy_(value)
            self.policy.critic_optimizer.load_state_dict(saved[1])
            self.policy.actor_optimizer.load_state_dict(saved[2])
        targets, values, means = self._last_targets
        live = data.mask.bool()
        weighted_td = (targets.values - values)[:, live]
        offsets = (targets.means - means)[live]
        (critic_grad, critic_step), (actor_grad, actor_step) = diag.optimizer_steps
        critic_loss, actor_loss, rho_mean = stats.tolist()[:3]
        diag.records.append(
            [
                self.num_timesteps,
                critic_loss,
                actor_loss,
                rho_mean,
                float(targets.rho[live].max()),
                float(offsets.abs().max()),
                float(weighted_td[0].abs().max()),
                float(weighted_td[-1].abs().max()),
                critic_grad,
                critic_step,
                actor_grad,
                actor_step,
                float((means[live].abs() > 0.999).float().mean()),
                float(data.rewards[live].max()),
                float(undo),
            ]
        )
        if len(diag.records) >= 5000:
            diag.flush()
        return stats

    ReMASTERPolicy._heads = heads_keeping_outputs
    ReMASTER._replay_passes = replay_passes_keeping_outputs
    ReMASTER._gradient_step = gradient_step_guarded
    RMSpropTF.step = optimizer_step_measured
    return diag


def load_diagnostics(branch_dir: Path) -> np.ndarray:
    """The per-update rows of one branch, (n_updates, len(COLUMNS))."""
    files = sorted(branch_dir.glob("diag_*.npy"))
    return np.concatenate([np.load(f) for f in files]) if files else np.zeros((0, len(COLUMNS)))


def summarize(out: Path, fork_at: int, skip: tuple[int, int], branches: Sequence[str], block: int = 25) -> str:
    """Markdown: each branch's success after the fork in blocks of ``block`` episodes, and the
    updates of the parent around the skipped window beside their typical size before the fork."""
    lines = [f"# Counterfactual branches forked at {fork_at:,} env steps", ""]
    run_csv = next((out / "run").rglob("episodes.csv"))
    parent = runner.read_episode_log(run_csv)
    after = parent["timesteps"] > fork_at
    outcomes = {"main (no change)": (parent["success"][after], parent["steps"][after])}
    for branch in branches:
        path = out / branch / "episodes.csv"
        if path.exists():
            rows = np.loadtxt(path, delimiter=",", ndmin=2)
            outcomes[branch] = (rows[:, 4], rows[:, 2])
    n = min(len(success) for success, _ in outcomes.values())
    edges = list(range(0, n - block + 1, block))
    lines += [f"Success rate (mean episode length) per {block} episodes after the fork:", ""]
    lines += ["| branch | " + " | ".join(f"{a + 1}-{a + block}" for a in edges) + " |"]
    lines += ["|---|" + "---|" * len(edges)]
    for name, (success, steps) in outcomes.items():
        cells = [f"{success[a:a + block].mean():.2f} ({steps[a:a + block].mean():.0f})" for a in edges]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    main_rows = load_diagnostics(out / "main")
    before = main_rows[(main_rows[:, 0] > fork_at - 50_000) & (main_rows[:, 0] < fork_at)]
    window = main_rows[(main_rows[:, 0] >= skip[0] - 10) & (main_rows[:, 0] <= skip[1] + 10)]
    shown = ("timesteps", "critic_loss", "actor_loss", "rho_mean", "actor_target_offset_max", "weighted_td_max_level_1",
             "weighted_td_max_level_2", "critic_step_norm", "actor_step_norm")
    index = [COLUMNS.index(name) for name in shown]
    lines += ["", f"Updates of the parent from {skip[0] - 10:,} to {skip[1] + 10:,} env steps (the skip branch undid "
              f"those from {skip[0]:,} to {skip[1]:,}), and the median and 99.9th percentile of the 50,000 env steps "
              "before the fork:", ""]
    lines += ["| " + " | ".join(shown) + " |", "|" + "---|" * len(shown)]
    for row in window:
        lines.append("| " + " | ".join(f"{row[i]:.4g}" if i else f"{int(row[i]):,}" for i in index) + " |")
    for label, q in (("median before", 50), ("99.9th pct before", 99.9)):
        lines.append(f"| {label} | " + " | ".join(f"{np.percentile(before[:, i], q):.4g}" for i in index[1:]) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", default="remaster", help="Variant of the rerun (default: remaster)")
    parser.add_argument("--seed", type=int, required=True, help="Seed of the run to rerun")
    parser.add_argument("--sequences", default="RGB", help="Phase sequences of the rerun (default: RGB)")
    parser.add_argument("--episodes", type=int, required=True, help="Episodes of the rerun's first phase")
    parser.add_argument("--decay-episodes", type=float, default=3000.0, help="Noise decay of the first phase (default: 3000)")
    parser.add_argument("--fork-at", type=int, required=True, help="Env steps at which to fork the branches")
    parser.add_argument("--skip", type=int, nargs=2, metavar=("LO", "HI"), required=True, help="Env steps whose updates the 'skip' branch undoes")
    parser.add_argument("--child-episodes", type=int, default=150, help="Episodes each branch runs after the fork (default: 150)")
    parser.add_argument("--out", type=Path, required=True, help="Output folder")
    parser.add_argument("--branches", type=parse_branches, default=DEFAULT_BRANCHES, help=f"Branches to fork (default {DEFAULT_BRANCHES})")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="Passed on to the rerun (as `python -m sb3_remaster.experiments run --set`)")
    parser.add_argument("--summarize", action="store_true", help="Only write summary.md of an existing --out")
    args = parser.parse_args(argv)

    def write_summary() -> None:
        text = summarize(args.out, args.fork_at, tuple(args.skip), list(args.branches))
        (args.out / "summary.md").write_text(text)
        print(text)

    if args.summarize:
        write_summary()
        return
    if args.out.exists() and any(args.out.iterdir()):
        parser.error(f"--out {args.out} is not empty: a rerun needs a fresh folder (or use --summarize)")
    if args.skip[0] < args.fork_at:
        parser.error(f"--skip LO ({args.skip[0]}) must not be before --fork-at ({args.fork_at})")
    if "skip" in args.branches and not args.branches["skip"]:  # the built-in skip branch undoes --skip
        args.branches["skip"] = {"skip": tuple(args.skip)}
    diag = instrument(args.out, args.fork_at, args.child_episodes, args.branches)
    run_args = ["run", "--variant", args.variant, "--seed", str(args.seed), "--out", str(args.out / "run"), "--no-progress",
                "--episodes", str(args.episodes), "--sequences", args.sequences, "--decay-episodes", str(args.decay_episodes)]
    run_args += [item for override in args.overrides for item in ("--set", override)]
    try:
        experiments_main(run_args)
    finally:
        diag.flush()
    failed = []
    for pid, branch in diag.children.items():  # the branches end on their own after --child-episodes
        _, status = os.waitpid(pid, 0)
        if os.waitstatus_to_exitcode(status) != 0:
            failed.append(f"{branch} (see {args.out / branch / 'error.txt'})")
    if not diag.children:
        sys.exit(f"the rerun never reached --fork-at {args.fork_at} env steps: no branches")
    if failed:
        sys.exit(f"branches failed: {', '.join(failed)}")
    write_summary()


if __name__ == "__main__":
    main(sys.argv[1:])
