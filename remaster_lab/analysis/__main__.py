"""
Command line of the analyses: ``python -m remaster_lab.analysis {record,consistency,pca,activity,clamp} ...``

Every command that reads episodes takes either recorded episodes (``.npz`` from ``record`` or
``RecordEpisodesCallback``) or a saved model (``.zip``), which is then recorded first. Each command
is a function of ``remaster_lab.analysis.commands`` (returning a dataclass); this module only parses
the options and prints. See ``docs/analysis.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

import torch as th

from remaster_lab.analysis import commands


def _say(text: str) -> None:
    print(text, flush=True)


def _env_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    kwargs = json.loads(args.env_kwargs) if getattr(args, "env_kwargs", None) else {}
    if getattr(args, "sequence", None):
        kwargs["sequence"] = args.sequence
    return kwargs


def _rollout(args: argparse.Namespace, episodes: int) -> commands.Rollout:
    """How a model given as input is recorded, from the rollout options."""
    labels = ("variant", "phase", "agent")
    meta = {key: getattr(args, key) for key in labels if getattr(args, key, None) is not None}
    return commands.Rollout(episodes, args.seed, _env_kwargs(args), args.deterministic, meta)


def _add_input_args(p: argparse.ArgumentParser, many: bool = False) -> None:
    if many:
        p.add_argument(
            "inputs", nargs="+", help="recorded episodes (.npz) or saved models (.zip), one per agent"
        )
    else:
        p.add_argument("input", help="recorded episodes (.npz) or a saved model (.zip)")
    g = p.add_argument_group("recording a model given as input")
    g.add_argument(
        "--record-episodes", type=int, default=100, help="episodes to record from a model (default 100)"
    )
    _add_rollout_args(g)


def _add_rollout_args(g: Any) -> None:
    g.add_argument("--seed", type=int, default=0, help="seed of the first scene and of the noise (default 0)")
    g.add_argument("--sequence", default=None, help="target order of the env, e.g. RGB (default), GBR, BGR")
    g.add_argument(
        "--env-kwargs", default=None, help="more env arguments as JSON, e.g. '{\"obs_scale\": 5.0}'"
    )
    g.add_argument("--deterministic", action="store_true", help="policy mean, no action or neuronal noise")
    g.add_argument("--variant", default=None, help="variant label (default: from the model, e.g. ReMASTER)")
    g.add_argument("--phase", default=None, help="phase label (default: the sequence)")
    g.add_argument("--agent", default=None, help="agent label (default: the model file name)")


def _add_select_args(p: argparse.ArgumentParser, default_last: int | None = None) -> None:
    p.add_argument(
        "--select",
        default="auto",
        choices=["auto", "successful", "completed", "all"],
        help="episodes to use: successful (the paper: sequence done within 50 steps), completed (all "
        "targets, any length), all; auto: successful, falling back to completed (then all) when too few",
    )
    p.add_argument(
        "--last", type=int, default=default_last, help="only the last N episode numbers of the recording"
    )
    p.add_argument("--every", type=int, default=None, help="only episode numbers divisible by N (e.g. 100)")


# ----- commands ----------------------------------------------------------------------------------
def cmd_record(args: argparse.Namespace) -> int:
    result = commands.record(args.model, args.out, _rollout(args, args.episodes), max_steps=args.max_steps)
    _say(result.summary())
    return 0


def cmd_consistency(args: argparse.Namespace) -> int:
    result = commands.consistency(
        args.inputs, args.out_dir, _rollout(args, args.record_episodes), args.select, args.last, args.every,
        args.steps, center=args.center, say=_say,
    )
    _say(result.summary())
    return 0


def cmd_pca(args: argparse.Namespace) -> int:
    result = commands.pca(
        args.input, args.out_dir, _rollout(args, args.record_episodes), args.episodes, args.select, args.last,
        args.every, say=_say,
    )
    _say(result.summary())
    return 0


def cmd_activity(args: argparse.Namespace) -> int:
    result = commands.activity(
        args.input, args.out_dir, _rollout(args, args.record_episodes), args.episodes, args.neurons,
        args.pick, args.select, args.last, args.every, say=_say,
    )
    _say(result.summary())
    return 0


def cmd_clamp(args: argparse.Namespace) -> int:
    result = commands.clamp(
        args.model,
        level=args.level,
        out_dir=args.out_dir,
        env_kwargs=_env_kwargs(args),
        recording=args.recording,
        record_episodes=args.record_episodes,
        seed=args.seed,
        deterministic=args.deterministic,
        select=args.select,
        last=args.last,
        every=args.every,
        episodes=args.episodes,
        scenes=args.scenes,
        scene_seed=args.scene_seed,
        max_steps=args.max_steps,
        say=_say,
    )
    result.report(_say)
    return 0


# ----- parser ------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m remaster_lab.analysis",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser(
        "record", help="roll out a saved model and record its episodes (.npz + per-episode .csv)"
    )
    p.add_argument("model", help="saved ReMASTER model (.zip)")
    p.add_argument("--out", required=True, help="the .npz file to write")
    p.add_argument("--episodes", type=int, default=100, help="episodes to record (default 100)")
    p.add_argument("--max-steps", type=int, default=None, help="cut episodes after this many steps")
    _add_rollout_args(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("consistency", help="consistency in representing sub-goals (Table 1), per level")
    _add_input_args(p, many=True)
    _add_select_args(p)
    p.add_argument(
        "--steps", type=int, default=30, help="normalised steps (default 30: reaches at 10, 20, 30)"
    )
    p.add_argument(
        "--center",
        action="store_true",
        help="subtract each profile's mean (Pearson) instead of the raw cosine",
    )
    p.add_argument("--out-dir", default="analysis", help="output folder (default ./analysis)")
    p.set_defaults(func=cmd_consistency)

    p = sub.add_parser("pca", help="PCA of c per level, coloured by sub-goal (Figure 3b)")
    _add_input_args(p)
    _add_select_args(p)
    p.add_argument(
        "--episodes", type=int, default=10, help="the last N selected episodes (default 10, as the paper)"
    )
    p.add_argument("--out-dir", default="analysis", help="output folder (default ./analysis)")
    p.set_defaults(func=cmd_pca)

    p = sub.add_parser(
        "activity", help="neuron outputs, wheel actions and trajectories of a few episodes (Figure 3a)"
    )
    _add_input_args(p)
    _add_select_args(p)
    p.add_argument(
        "--episodes", type=int, default=3, help="the last N selected episodes, side by side (default 3)"
    )
    p.add_argument("--neurons", type=int, default=7, help="neurons shown per level (default 7)")
    p.add_argument(
        "--pick",
        default="first",
        choices=["first", "variable"],
        help="which neurons: the first N (the paper) or the N most variable over the episodes shown",
    )
    p.add_argument("--out-dir", default="analysis", help="output folder (default ./analysis)")
    p.set_defaults(func=cmd_activity)

    p = sub.add_parser("clamp", help="hold a level at its mean state of each sub-goal segment (Figure 5)")
    p.add_argument("model", help="saved ReMASTER model (.zip, MTSRNN)")
    p.add_argument(
        "--recording",
        default=None,
        help="episodes (.npz) to take the clamp states from (default: record now)",
    )
    p.add_argument(
        "--record-episodes",
        type=int,
        default=100,
        help="episodes to record when no --recording (default 100)",
    )
    p.add_argument(
        "--level", default="high", help="level to clamp: high (default), low, or an index (0 = low)"
    )
    p.add_argument(
        "--episodes", type=int, default=50, help="start scenes per clamp for the fractions (default 50)"
    )
    p.add_argument("--scenes", type=int, default=5, help="scenes drawn per row of the figure (default 5)")
    p.add_argument(
        "--scene-seed", type=int, default=10_000, help="seed of the first start scene (default 10000)"
    )
    p.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="cut clamped episodes after this many steps (default: the env's 128)",
    )
    _add_rollout_args(p)
    _add_select_args(p)
    p.add_argument("--out-dir", default="analysis", help="output folder (default ./analysis)")
    p.set_defaults(func=cmd_clamp)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    th.set_num_threads(1)
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except commands.AnalysisError as error:
        raise SystemExit(str(error)) from None


if __name__ == "__main__":
    sys.exit(main())
