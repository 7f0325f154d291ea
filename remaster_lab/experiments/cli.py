"""Command line: ``python -m remaster_lab.experiments {run,sweep,plot,variants} ...`` (see ``docs/experiments.md``)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from remaster_lab.experiments.overrides import parse_override
from remaster_lab.experiments.plotting import plot_results
from remaster_lab.experiments.protocol import (
    PAPER_DECAY_EPISODES,
    PAPER_EPISODES,
    PAPER_SEQUENCES,
    make_protocol,
    parse_float_list,
    parse_int_list,
    parse_names,
    parse_seeds,
)
from remaster_lab.experiments.runner import run_dir_for, run_experiment
from remaster_lab.experiments.sweep import run_sweep
from remaster_lab.experiments.variants import VARIANTS


def _protocol_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("protocol and settings")
    group.add_argument(
        "--episodes",
        type=parse_int_list,
        default=None,
        help=f"episode budget of each phase (default {','.join(map(str, PAPER_EPISODES))})",
    )
    group.add_argument(
        "--sequences",
        type=parse_names,
        default=None,
        help=f"target order of each phase (default {','.join(PAPER_SEQUENCES)})",
    )
    group.add_argument(
        "--decay-episodes",
        type=parse_float_list,
        default=None,
        help="time constant T of both noise schedules in each phase, exp(-episode/T) (default "
        f"{','.join(f'{d:g}' for d in PAPER_DECAY_EPISODES)}); it does not scale with --episodes",
    )
    group.add_argument(
        "--set",
        dest="overrides",
        type=parse_override,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override an argument of the variant: a ReMASTER argument (buffer_size=50000), policy.NAME "
        "(policy.level_sizes=[20,10]), env.NAME (env.max_episode_steps=64); VARIANT:KEY=VALUE for one variant "
        "only. Repeatable; part of the run's identity for resuming.",
    )
    group.add_argument("--device", default="cpu", help="torch device (default cpu)")
    group.add_argument(
        "--checkpoint-minutes",
        type=float,
        default=5.0,
        help="checkpoint at the first rollout boundary after an episode end this many minutes after the last "
        "(default 5; 0: after every episode)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m remaster_lab.experiments",
        description="The ReMASTER paper's consecutive relearning experiment: single runs, sweeps, plots.",
    )
    commands = parser.add_subparsers(dest="command", required=True)

    run = commands.add_parser(
        "run", help="run one agent through the protocol (resumes; skips a finished run)"
    )
    run.add_argument(
        "--variant",
        required=True,
        choices=list(VARIANTS),
        metavar="VARIANT",
        help="see the 'variants' command",
    )
    run.add_argument("--seed", type=int, required=True)
    run.add_argument("--out", required=True, help="results directory; the run goes to OUT/VARIANT/seed_SEED")
    run.add_argument("--torch-threads", type=int, default=1, help="torch threads (default 1)")
    run.add_argument("--no-progress", action="store_true", help="no episode progress bar")
    run.add_argument("--verbose", action="store_true", help="also print SB3's training logs")
    _protocol_arguments(run)

    sweep = commands.add_parser("sweep", help="run every (variant, seed) as an independent job")
    sweep.add_argument(
        "--variants", required=True, type=parse_names, help="comma-separated, e.g. remaster,remaster-det,lstm"
    )
    sweep.add_argument("--seeds", required=True, type=parse_seeds, help="e.g. 0-19 or 0,1,5")
    sweep.add_argument("--out", required=True, help="results directory")
    sweep.add_argument(
        "--backend", choices=["local", "ray"], default="local", help="process pool here (default) or Ray"
    )
    sweep.add_argument(
        "--workers", type=int, default=None, help="jobs at once (local default: the CPU count)"
    )
    sweep.add_argument(
        "--address", default=None, help="Ray cluster address (default: start a local Ray instance)"
    )
    sweep.add_argument("--no-progress", action="store_true", help="no progress display")
    _protocol_arguments(sweep)

    plot = commands.add_parser("plot", help="success-rate curves per phase and the final-success table")
    plot.add_argument("dir", help="results directory (searched recursively for runs)")
    plot.add_argument("--window", type=int, default=100, help="moving window in episodes (default 100)")
    plot.add_argument(
        "--final", type=int, default=1000, help="last episodes of each phase for the table (default 1000)"
    )
    plot.add_argument("--variants", type=parse_names, default=None, help="only these variants")
    plot.add_argument("--output", default=None, help="output path prefix (default DIR/success_rate)")
    plot.add_argument(
        "--complete-only",
        action="store_true",
        help="curves only of phases that a run finished (not of runs still going)",
    )

    listing = commands.add_parser("variants", help="list the variants and the arguments they set")
    listing.add_argument("--markdown", action="store_true", help="as a Markdown table")
    return parser


def _protocol(args: argparse.Namespace):
    return make_protocol(args.episodes, args.sequences, args.decay_episodes)


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    return dict(args.overrides)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "run":
            return _cmd_run(args)
        if args.command == "sweep":
            return _cmd_sweep(args)
        if args.command == "plot":
            return _cmd_plot(args)
        return _cmd_variants(args)
    except (ValueError, ImportError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


def _cmd_run(args: argparse.Namespace) -> int:
    protocol = _protocol(args)
    print(f"{args.variant} seed {args.seed} -> {run_dir_for(args.out, args.variant, args.seed)}", flush=True)

    def report(event: str, model: Any, phase: Any) -> None:
        if event == "phase_start":
            done = model.schedule_episode
            start = f"resuming at episode {done}" if done else "starting"
            print(f"phase {phase.index} ({phase.sequence}, {phase.episodes} episodes): {start}", flush=True)
        else:
            recent = list(model.ep_success_buffer)
            rate = f"{sum(recent) / len(recent):.3f}" if recent else "n/a"
            print(
                f"phase {phase.index} ({phase.sequence}) done: success rate of the last {len(recent)} episodes {rate}",
                flush=True,
            )

    result = run_experiment(
        args.variant,
        args.seed,
        args.out,
        protocol=protocol,
        overrides=_overrides(args),
        device=args.device,
        checkpoint_minutes=args.checkpoint_minutes,
        progress_bar=not args.no_progress and sys.stderr.isatty(),
        verbose=int(args.verbose),
        torch_threads=args.torch_threads,
        handle_signals=True,
        phase_callback=report,
    )
    if result.status == "skipped":
        print("already finished: skipped")
    elif result.status == "interrupted":
        print(f"interrupted after {result.episodes} episodes; the same command resumes from the checkpoint")
        return 130
    else:
        print(
            f"finished: {result.episodes} episodes, {result.timesteps} steps, {result.seconds:.0f} s this session"
        )
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    try:
        result = run_sweep(
            args.variants,
            args.seeds,
            args.out,
            protocol=_protocol(args),
            overrides=_overrides(args),
            backend=args.backend,
            workers=args.workers,
            address=args.address,
            device=args.device,
            checkpoint_minutes=args.checkpoint_minutes,
            show_progress=not args.no_progress,
        )
    except KeyboardInterrupt:
        print("interrupted; run the same command to resume", file=sys.stderr)
        return 130
    print(
        f"sweep: {len(result.finished)} finished, {len(result.skipped)} skipped (done before), "
        f"{len(result.interrupted)} interrupted, {len(result.failed)} failed"
    )
    for name, error in result.failed.items():
        print(f"--- {name} failed:\n{error}", file=sys.stderr)
    if result.failed:
        return 1
    return 130 if result.interrupted else 0


def _cmd_plot(args: argparse.Namespace) -> int:
    written = plot_results(
        args.dir,
        window=args.window,
        last=args.final,
        variants=args.variants,
        output=args.output,
        complete_only=args.complete_only,
    )
    print(written["table_md"].read_text())
    for kind, path in written.items():
        print(f"{kind}: {path}")
    return 0


def _cmd_variants(args: argparse.Namespace) -> int:
    if args.markdown:
        print("| variant | paper | what it changes | arguments |")
        print("|---|---|---|---|")
        for variant in VARIANTS.values():
            print(f"| `{variant.name}` | {variant.paper} | {variant.description} | {variant.arguments()} |")
        return 0
    for variant in VARIANTS.values():
        print(
            f"{variant.name:22s} {variant.paper}\n{'':22s} {variant.description}\n{'':22s} {variant.arguments()}"
        )
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
