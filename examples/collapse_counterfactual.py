"""
What makes a ReMASTER agent collapse? A deterministic rerun of one run of the protocol, forked into
counterfactual branches just before a collapse.

Training is deterministic on the CPU (one torch thread), and a run stopped and resumed is the same
run. This script reruns a run with per-update diagnostics (``CounterfactualReMASTER``, a ReMASTER
subclass that records every update through the ``_on_gradient_step`` hook), stops it at
``--fork-at`` env steps with a checkpoint, and resumes a copy of that checkpoint once per branch.
Every branch therefore shares every random stream with the parent (the env, the action noise, the
neuronal noise, the replay sampling) and differs only in the one change it makes:

- ``replica``: no change (checks that the branches stay identical to the parent);
- ``skip``: the updates made between ``--skip LO HI`` env steps run as usual (same random draws)
  but their change to the weights and optimiser state is undone;
- ``NAME:KEY=VALUE[;KEY=VALUE]``: ReMASTER arguments read at every update (``LIVE_SETTINGS``) set
  from the fork on, e.g. ``rho1:rho_max=1`` (the importance ratio truncated at 1 instead of 16) or
  ``clip1:max_grad_norm=1``; or ``NAME:skip=LO-HI``, the updates of another window undone (a
  control for ``skip``).

``--branches`` lists them (default ``replica,skip,rho1:rho_max=1``). The parent then resumes and
goes on unchanged to ``--episodes``. Output under ``--out``:

- ``run/``: the rerun's run folder (as ``python -m remaster_lab.experiments run`` writes it);
- ``<branch>/run/``: each branch's run folder, resumed from the fork and stopped after
  ``--child-episodes`` episodes (it keeps the fork's checkpoint);
- ``<branch>/diag_*.npy`` (``main`` for the parent): one row per update with the columns of
  ``COLUMNS``.

Example (ReMASTER seed 4 collapsed at episode 3,786, 349,554 env steps)::

    python examples/collapse_counterfactual.py --seed 4 --episodes 3950 --fork-at 349300 \\
        --skip 349530 349542 --child-episodes 150 --out results/collapse/remaster_seed4

The diagnostics read tensors and never draw random numbers, so the rerun equals the original run
where that run took the update in parts: a run before the fused update (b462d75) or with
``fused_update=False``. Overriding ``_on_gradient_step`` keeps this script on the update in parts,
whose neuronal noise is torch's, so a run made on the fused update (the default since then; its
``config.json`` sessions say ``"fused_update": true``) is not rerun but forked into another run.
"""

from __future__ import annotations

import argparse
import copy
import multiprocessing
import os
import shutil
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from remaster_lab.experiments.overrides import parse_override
from remaster_lab.experiments.protocol import Phase, make_protocol
from remaster_lab.experiments.run_dir import RunDir, read_episode_log
from remaster_lab.experiments.runner import run_experiment
from sb3_remaster import ReMASTER
from sb3_remaster.common.type_aliases import ReplayOutputs, SequenceReplayBufferSamples, TrainingTargets, UpdateStats

COLUMNS = (
    "timesteps",  # env steps at the update
    "critic_loss",
    "actor_loss",
    "rho_mean",
    "rho_max",  # over the live positions of the batch, after truncation
    "actor_target_offset_max",  # max |mean target - mean| = rho * delta_1 * |a - mu| / (2 sigma^2)
    "weighted_td_max_level_1",  # max |rho * delta_l|, the critic's target offset
    "weighted_td_max_level_2",
    "critic_grad_norm",  # the gradient the critic optimiser stepped with (after any max_grad_norm clip)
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
#: Rows of diagnostics kept in memory before they are written
FLUSH_EVERY = 5000


def parse_branches(text: str) -> dict[str, dict[str, Any]]:
    """``replica,skip,rho1:rho_max=1`` -> {"replica": {}, "skip": {}, "rho1": {"rho_max": 1.0}};
    ``NAME:skip=LO-HI`` undoes the updates of its own window (a control for ``--skip``)."""
    branches: dict[str, dict[str, Any]] = {}
    for item in text.split(","):
        name, _, settings = item.partition(":")
        if name in branches or name in ("main", "run") or not name.isidentifier():
            raise argparse.ArgumentTypeError(
                f"branch names must be distinct identifiers other than main and run, got {name!r}"
            )
        if not settings and name not in ("replica", "skip"):
            raise argparse.ArgumentTypeError(
                f"branch {name!r} needs settings (NAME:KEY=VALUE) or must be replica or skip"
            )
        changes: dict[str, Any] = {}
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


class CounterfactualReMASTER(ReMASTER):
    """
    ReMASTER that records every update (``COLUMNS``) into ``diagnostics_dir`` and undoes the updates
    made inside ``skip_window`` (env steps, inclusive). Both are set after construction or loading
    (``configure_branch``), so they are not part of the run's identity.
    """

    diagnostics_dir: Path | None = None
    skip_window: tuple[int, int] | None = None
    #: What a branch sets up in this process only, never saved with the model
    _BRANCH_ATTRIBUTES = (
        "diagnostics_dir", "skip_window", "_records", "_optimizer_steps", "_before_step", "_step_grad_norm",
        "_hooks_registered", "_undo",
    )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), *self._BRANCH_ATTRIBUTES]

    def configure_branch(self, diagnostics_dir: Path, changes: dict[str, Any] | None = None) -> None:
        """Where this process writes its diagnostics, and the branch's changes (``parse_branches``)."""
        self.diagnostics_dir = Path(diagnostics_dir)
        self.diagnostics_dir.mkdir(parents=True, exist_ok=True)
        self._records: list[list[float]] = []
        self._optimizer_steps: list[tuple[float, float]] = []
        self._before_step: list[th.Tensor] = []
        for key, value in (changes or {}).items():
            if key == "skip":
                self.skip_window = value
            else:
                setattr(self, key, value)
        self._check_arguments()
        if not getattr(self, "_hooks_registered", False):
            for optimizer in (self.policy.critic_optimizer, self.policy.actor_optimizer):
                optimizer.register_step_pre_hook(self._measure_before_step)
                optimizer.register_step_post_hook(self._measure_after_step)
            self._hooks_registered = True

    def _measure_before_step(self, optimizer: th.optim.Optimizer, args: Any, kwargs: Any) -> None:
        params = [p for group in optimizer.param_groups for p in group["params"]]
        self._before_step = [p.detach().clone() for p in params]
        grads = [p.grad for p in params if p.grad is not None]
        self._step_grad_norm = float(th.nn.utils.get_total_norm(grads)) if grads else 0.0

    def _measure_after_step(self, optimizer: th.optim.Optimizer, args: Any, kwargs: Any) -> None:
        params = [p for group in optimizer.param_groups for p in group["params"]]
        step = th.nn.utils.get_total_norm([p.detach() - before for p, before in zip(params, self._before_step)])
        self._optimizer_steps.append((self._step_grad_norm, float(step)))

    def gradient_step(self, data: SequenceReplayBufferSamples) -> UpdateStats:
        self._optimizer_steps = []
        window = self.skip_window
        self._undo = window is not None and window[0] <= self.num_timesteps <= window[1]
        if not self._undo:
            return super().gradient_step(data)
        saved = (
            copy.deepcopy(self.policy.state_dict()),
            copy.deepcopy(self.policy.critic_optimizer.state_dict()),
            copy.deepcopy(self.policy.actor_optimizer.state_dict()),
        )
        saved_target = None if self.target_policy is None else copy.deepcopy(self.target_policy.state_dict())
        stats = super().gradient_step(data)
        self.policy.load_state_dict(saved[0])
        self.policy.critic_optimizer.load_state_dict(saved[1])
        self.policy.actor_optimizer.load_state_dict(saved[2])
        if self.target_policy is not None and saved_target is not None:
            self.target_policy.load_state_dict(saved_target)
        return stats

    def _on_gradient_step(
        self,
        data: SequenceReplayBufferSamples,
        targets: TrainingTargets,
        stats: UpdateStats,
        replay: ReplayOutputs | None = None,
    ) -> None:
        if self.diagnostics_dir is None or replay is None:
            return
        live = data.mask.bool()  # pass A's values and means (replay), for the target offsets
        weighted_td = (targets.values - replay.values)[:, live]
        offsets = (targets.means - replay.means)[live]
        (critic_grad, critic_step), (actor_grad, actor_step) = self._optimizer_steps
        self._records.append(
            [
                self.num_timesteps,
                stats.critic_loss.item(),
                stats.actor_loss.item(),
                stats.rho_mean.item(),
                float(targets.rho[live].max()),
                float(offsets.abs().max()),
                float(weighted_td[0].abs().max()),
                float(weighted_td[-1].abs().max()),
                critic_grad,
                critic_step,
                actor_grad,
                actor_step,
                float((replay.means[live].abs() > 0.999).float().mean()),
                float(data.rewards[live].max()),
                float(self._undo),
            ]
        )
        if len(self._records) >= FLUSH_EVERY:
            self.flush_diagnostics()

    def flush_diagnostics(self) -> None:
        """Write the records kept in memory as the next ``diag_NNNN.npy``."""
        if self.diagnostics_dir is not None and self._records:
            index = len(list(self.diagnostics_dir.glob("diag_*.npy")))
            np.save(self.diagnostics_dir / f"diag_{index:04d}.npy", np.array(self._records))
            self._records.clear()


class StopAfterEpisodes(BaseCallback):
    """Ends ``learn`` once ``n`` more episodes have finished (a branch's length)."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.n, self.seen = n, 0

    def _on_step(self) -> bool:
        self.seen += int(np.sum(self.locals["dones"]))
        return self.seen < self.n


def load_diagnostics(branch_dir: Path) -> np.ndarray:
    """The per-update rows of one branch, (n_updates, len(COLUMNS))."""
    files = sorted(branch_dir.glob("diag_*.npy"))
    return np.concatenate([np.load(f) for f in files]) if files else np.zeros((0, len(COLUMNS)))


def _copy_run(source: RunDir, target: RunDir) -> None:
    """A branch's copy of the parent's run folder at the fork: small files copied, the checkpoint's
    large files hard-linked (checkpoints are replaced, never written in place)."""
    target.root.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(
        source.root, target.root, ignore=shutil.ignore_patterns(".lock", source.checkpoint_dir.name, "tb")
    )
    shutil.copytree(source.checkpoint_dir, target.checkpoint_dir, copy_function=os.link)


def _fork_context() -> multiprocessing.context.BaseContext:
    # Forked workers see CounterfactualReMASTER as __main__'s, as the run folders record it (a spawned
    # worker would see __mp_main__'s and be refused as another run's class)
    if "fork" not in multiprocessing.get_all_start_methods():
        raise SystemExit("collapse_counterfactual.py forks its branch processes: it needs a POSIX system")
    return multiprocessing.get_context("fork")


def run_branch(spec: dict[str, Any]) -> str:
    """Resume one branch from its copy of the fork's checkpoint; returns its name."""
    name, changes, out = spec["name"], spec["changes"], Path(spec["out"])
    models: list[CounterfactualReMASTER] = []

    def configure(event: str, model: ReMASTER, phase: Phase) -> None:
        if event == "phase_start":
            assert isinstance(model, CounterfactualReMASTER)
            model.configure_branch(out / name, changes)
            models.append(model)

    result = run_experiment(
        spec["variant"],
        spec["seed"],
        out / name / "run",
        protocol=spec["protocol"],
        overrides=spec["overrides"],
        torch_threads=1,
        model_class=CounterfactualReMASTER,
        phase_callback=configure,
        callbacks=lambda model, phase: [StopAfterEpisodes(spec["child_episodes"])],
    )
    for model in models:
        model.flush_diagnostics()
    if result.status == "finished":
        raise RuntimeError(
            f"branch {name}: the phase ended before --child-episodes ({spec['child_episodes']}) episodes"
        )
    return name


def branch_outcomes(out: Path, fork_at: int, branches: Sequence[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Success and length of every episode after the fork, for the parent and each branch (also from
    an ``--out`` written by the earlier, forking version of this script)."""
    parent = read_episode_log(next((out / "run").rglob("episodes.csv")))
    after = parent["timesteps"] > fork_at
    outcomes = {"main (no change)": (parent["success"][after], parent["steps"][after])}
    for branch in branches:
        runs = list((out / branch / "run").rglob("episodes.csv"))
        if runs:
            log = read_episode_log(runs[0])
            keep = log["timesteps"] > fork_at
            outcomes[branch] = (log["success"][keep], log["steps"][keep])
        elif (out / branch / "episodes.csv").exists():  # earlier version: phase episode, steps, length, return, success
            rows = np.loadtxt(out / branch / "episodes.csv", delimiter=",", ndmin=2)
            outcomes[branch] = (rows[:, 4], rows[:, 2])
    return outcomes


def summarize(out: Path, fork_at: int, skip: tuple[int, int], branches: Sequence[str], block: int = 25) -> str:
    """Markdown: each branch's success after the fork in blocks of ``block`` episodes, and the
    updates of the parent around the skipped window beside their typical size before the fork."""
    lines = [f"# Counterfactual branches forked at {fork_at:,} env steps", ""]
    outcomes = branch_outcomes(out, fork_at, branches)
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
    if len(before):
        for label, q in (("median before", 50), ("99.9th pct before", 99.9)):
            lines.append(
                f"| {label} | " + " | ".join(f"{np.percentile(before[:, i], q):.4g}" for i in index[1:]) + " |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--variant", default="remaster", help="Variant of the rerun (default: remaster)")
    parser.add_argument("--seed", type=int, required=True, help="Seed of the run to rerun")
    parser.add_argument("--sequence", default="RGB", help="Target order of the rerun's one phase (default: RGB)")
    parser.add_argument("--episodes", type=int, required=True, help="Episodes of the rerun's phase")
    parser.add_argument("--decay-episodes", type=float, default=3000.0, help="Noise decay of the phase (default: 3000)")
    parser.add_argument("--fork-at", type=int, required=True, help="Env steps at which to fork the branches")
    parser.add_argument(
        "--skip",
        type=int,
        nargs=2,
        metavar=("LO", "HI"),
        required=True,
        help="Env steps whose updates the 'skip' branch undoes",
    )
    parser.add_argument(
        "--child-episodes", type=int, default=150, help="Episodes each branch runs after the fork (default: 150)"
    )
    parser.add_argument("--out", type=Path, required=True, help="Output folder")
    parser.add_argument(
        "--branches",
        type=parse_branches,
        default=DEFAULT_BRANCHES,
        help=f"Branches to fork (default {DEFAULT_BRANCHES})",
    )
    parser.add_argument("--jobs", type=int, default=1, help="Branches run at once, one process each (default: 1)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        type=parse_override,
        help="Passed on to the rerun (as `python -m remaster_lab.experiments run --set`)",
    )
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
    protocol = make_protocol(episodes=[args.episodes], sequences=[args.sequence], decay_episodes=[args.decay_episodes])
    overrides = dict(args.overrides)
    common: dict[str, Any] = dict(
        protocol=protocol, overrides=overrides, torch_threads=1, model_class=CounterfactualReMASTER
    )
    parent: list[CounterfactualReMASTER] = []

    def configure_parent(event: str, model: ReMASTER, phase: Phase) -> None:
        if event == "phase_start":
            assert isinstance(model, CounterfactualReMASTER)
            model.configure_branch(args.out / "main")
            parent[:] = [model]
        elif event == "phase_end":
            assert isinstance(model, CounterfactualReMASTER)
            model.flush_diagnostics()

    # 1. the rerun up to the fork, which leaves a checkpoint there
    result = run_experiment(
        args.variant,
        args.seed,
        args.out / "run",
        stop_at_timesteps=args.fork_at,
        phase_callback=configure_parent,
        **common,
    )
    for model in parent:
        model.flush_diagnostics()
    if result.status != "interrupted":
        sys.exit(f"the rerun never reached --fork-at {args.fork_at} env steps: no branches")
    # 2. every branch from a copy of that checkpoint
    source = RunDir.of(args.out / "run", args.variant, args.seed)
    specs = []
    for name, changes in args.branches.items():
        _copy_run(source, RunDir.of(args.out / name / "run", args.variant, args.seed))
        specs.append(dict(name=name, changes=changes, out=str(args.out), variant=args.variant, seed=args.seed,
                          child_episodes=args.child_episodes, protocol=protocol, overrides=overrides))
    with ProcessPoolExecutor(max_workers=max(1, args.jobs), mp_context=_fork_context()) as pool:
        failed = []
        for spec, future in [(spec, pool.submit(run_branch, spec)) for spec in specs]:
            try:
                future.result()
            except Exception as error:  # noqa: BLE001  (report every branch, then fail)
                failed.append(f"{spec['name']}: {error}")
    # 3. the parent, unchanged, to the end of its phases
    run_experiment(args.variant, args.seed, args.out / "run", phase_callback=configure_parent, **common)
    for model in parent:
        model.flush_diagnostics()
    if failed:
        sys.exit("branches failed: " + "; ".join(failed))
    write_summary()


if __name__ == "__main__":
    main(sys.argv[1:])
