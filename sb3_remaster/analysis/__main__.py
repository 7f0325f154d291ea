"""
Command line of the analyses: ``python -m sb3_remaster.analysis {record,consistency,pca,activity,clamp} ...``

Every command that reads episodes takes either recorded episodes (``.npz`` from ``record`` or
``RecordEpisodesCallback``) or a saved model (``.zip``), which is then recorded first. See
``docs/analysis.md``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from sb3_remaster.analysis import clamping, consistency, plots
from sb3_remaster.analysis.recording import EpisodeRecording, record_episodes


# ----- helpers -----------------------------------------------------------------------------------
def write_csv(path: str, rows: Sequence[Mapping[str, Any]], fieldnames: Sequence[str] | None = None) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if fieldnames is None:
        fieldnames = list(dict.fromkeys(key for row in rows for key in row))
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(fieldnames))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _csv_value(row.get(k, "")) for k in fieldnames})
    return path


def _csv_value(value: Any) -> Any:
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    if isinstance(value, (list, tuple, np.ndarray)):
        return " ".join(str(v) for v in np.asarray(value).reshape(-1).tolist())
    return value


def _say(text: str) -> None:
    print(text, flush=True)


def load_model(path: str) -> Any:
    from sb3_remaster import ReMASTER

    return ReMASTER.load(path, device="cpu")


def _env_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    kwargs = json.loads(args.env_kwargs) if getattr(args, "env_kwargs", None) else {}
    if getattr(args, "sequence", None):
        kwargs["sequence"] = args.sequence
    return kwargs


def _record_meta(args: argparse.Namespace) -> dict[str, Any]:
    meta = {}
    for key in ("variant", "phase", "agent"):
        value = getattr(args, key, None)
        if value is not None:
            meta[key] = value
    return meta


def load_input(path: str, args: argparse.Namespace) -> EpisodeRecording:
    """Recorded episodes from a ``.npz``, or recorded now from a saved model (``.zip``)."""
    if path.endswith(".npz"):
        return EpisodeRecording.load(path)
    if not os.path.exists(path) and os.path.exists(path + ".zip"):
        path += ".zip"
    model = load_model(path)
    meta = _record_meta(args)
    meta.setdefault("agent", os.path.splitext(os.path.basename(path))[0])
    n = args.record_episodes
    _say(f"recording {n} episodes of {path} (seed {args.seed}) ...")
    return record_episodes(
        model, _env_kwargs(args), n, seed=args.seed, deterministic=args.deterministic, meta=meta
    )


def choose(
    recording: EpisodeRecording,
    select: str,
    last: int | None,
    minimum: int,
    allow_all: bool,
    every: int | None = None,
) -> tuple[EpisodeRecording, str]:
    """
    Episodes for an analysis; ``select="auto"`` takes successful episodes if there are at least
    ``minimum``, else completed ones, else (where the analysis allows it) all, and says so.
    """
    if select != "auto":
        return recording.select(select, last, every)
    order = ["successful", "completed"] + (["all"] if allow_all else [])
    text = ""
    for which in order:
        chosen, text = recording.select(which, last, every)
        if chosen.n_episodes >= minimum:
            if which != "successful":
                text += f" (fallback: fewer than {minimum} successful episodes)"
            return chosen, text
    return chosen, text + f" (fallback: fewer than {minimum} usable episodes)"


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
    model = load_model(args.model)
    meta = _record_meta(args)
    meta.setdefault("agent", os.path.splitext(os.path.basename(args.model))[0])
    rec = record_episodes(
        model,
        _env_kwargs(args),
        args.episodes,
        seed=args.seed,
        deterministic=args.deterministic,
        max_steps=args.max_steps,
        meta=meta,
    )
    path = rec.save(args.out)
    rows = []
    for e in range(rec.n_episodes):
        row = {
            "episode": int(rec.episode_index[e]),
            "scene_seed": int(rec.scene_seed[e]),
            "length": int(rec.lengths[e]),
            "success": bool(rec.success[e]),
            "completed": bool(rec.completed[e]),
            "return": float(rec.rewards[rec.steps(e)].sum()),
        }
        for k, letter in enumerate(rec.sequence):
            row[f"reach_step_{letter}"] = int(rec.reach_steps[e, k])
        rows.append(row)
    csv_path = write_csv(path[: -len(".npz")] + "_episodes.csv", rows)
    _say(
        f"recorded {rec.n_episodes} episodes of {rec.sequence}: success rate {rec.success.mean():.2f}, "
        f"completed {rec.completed.mean():.2f}, mean length {rec.lengths.mean():.1f}\n"
        f"  action std {rec.meta['action_std']:.3g}, neuronal noise x{rec.meta['noise_multiplier']:.3g}\n"
        f"wrote {path}\nwrote {csv_path}"
    )
    return 0


def cmd_consistency(args: argparse.Namespace) -> int:
    per_agent = []
    for path in args.inputs:
        rec = load_input(path, args)
        select = args.select
        chosen_select = select
        if select == "auto":
            chosen_select = (
                "successful"
                if rec.select("successful", args.last, args.every)[0].n_episodes >= 2
                else "completed"
            )
        elif select == "all":
            raise SystemExit("consistency needs completed episodes: --select successful, completed or auto")
        result = consistency.recording_consistency(
            rec, chosen_select, args.last, args.steps, center=args.center, every=args.every
        )
        note = result["selection"] + (
            " (fallback: fewer than 2 successful)"
            if select == "auto" and chosen_select != "successful"
            else ""
        )
        for level_name, value in result["levels"].items():  # type: ignore[union-attr]
            per_agent.append(
                {
                    "input": path,
                    "variant": rec.meta.get("variant", "ReMASTER"),
                    "phase": str(rec.meta.get("phase", rec.sequence)),
                    "agent": str(rec.meta.get("agent", os.path.basename(path))),
                    "level": level_name,
                    "consistency": value,
                    "n_episodes": result["n_episodes"],
                    "selection": note,
                }
            )
        _say(f"{path}: " + ", ".join(f"{k} {v:.3f}" for k, v in result["levels"].items()) + f"  [{note}]")  # type: ignore[union-attr]
    table = consistency.build_table(per_agent)
    out = args.out_dir
    files = [
        write_csv(os.path.join(out, "consistency_per_agent.csv"), per_agent),
        write_csv(os.path.join(out, "consistency_table.csv"), table),
    ]
    markdown = consistency.table_markdown(table, center=args.center)
    md_path = os.path.join(out, "consistency_table.md")
    with open(md_path, "w") as handle:
        handle.write(markdown)
    files.append(md_path)
    files.append(plots.plot_consistency(table, os.path.join(out, "consistency.png")))
    _say(markdown)
    _say("wrote " + "\nwrote ".join(files))
    return 0


def _chosen_for_plot(args: argparse.Namespace, what: str) -> tuple[EpisodeRecording, EpisodeRecording, str]:
    """The input's recording and its episodes chosen by ``--select/--last/--every`` (all allowed)."""
    rec = load_input(args.input, args)
    chosen, text = choose(rec, args.select, args.last, args.episodes, allow_all=True, every=args.every)
    if chosen.n_episodes == 0:
        raise SystemExit(f"no episodes to {what}: {text}")
    return rec, chosen, text


def cmd_pca(args: argparse.Namespace) -> int:
    rec, chosen, text = _chosen_for_plot(args, "analyse")
    chosen = chosen.subset(np.arange(max(0, chosen.n_episodes - args.episodes), chosen.n_episodes))
    title = f"PCA of c, {chosen.n_episodes} episodes (sequence {rec.sequence}; {text})"
    png, rows = plots.plot_pca(chosen, os.path.join(args.out_dir, "pca.png"), title=title)
    csv_path = write_csv(os.path.join(args.out_dir, "pca.csv"), rows)
    per_level, _ = plots.pca_rows(chosen)
    var_rows = [
        {
            "level": chosen.level_name(level),
            "pc1_variance_ratio": float(r[0]),
            "pc2_variance_ratio": float(r[1]),
            "selection": text,
        }
        for level, (_, r) in per_level.items()
    ]
    var_path = write_csv(os.path.join(args.out_dir, "pca_variance.csv"), var_rows)
    _say(f"PCA on {chosen.n_episodes} episodes ({text})\nwrote {png}\nwrote {csv_path}\nwrote {var_path}")
    return 0


def cmd_activity(args: argparse.Namespace) -> int:
    rec, chosen, text = _chosen_for_plot(args, "show")
    episodes = list(range(max(0, chosen.n_episodes - args.episodes), chosen.n_episodes))
    shown = chosen.subset(episodes)
    neurons = {}
    for level in range(chosen.n_levels):
        size = chosen.c[level].shape[1]
        if args.pick == "variable":  # the most variable over the episodes shown (saturated units say little)
            order = np.argsort(-shown.c[level].std(axis=0), kind="stable")
            neurons[level] = sorted(order[: args.neurons].tolist())
        else:
            neurons[level] = list(range(min(args.neurons, size)))
    which = "first" if args.pick == "first" else "most variable"
    title = (
        f"Activity of the {which} {args.neurons} neurons per level (sequence {rec.sequence}; {text}); "
        "dashed: target reached"
    )
    png = plots.plot_activity(
        chosen, episodes, os.path.join(args.out_dir, "activity.png"), args.neurons, title, neurons=neurons
    )
    rows = []
    for e in episodes:
        ep = chosen.episode(e)
        for t in range(len(ep["rewards"])):
            row: dict[str, Any] = {"episode": ep["episode_index"], "step": t}
            for level in range(chosen.n_levels):
                name = chosen.level_name(level).replace(" ", "_")
                for k in neurons[level]:
                    row[f"{name}_c{k + 1}"] = float(ep["c"][level][t, k])
            row.update(
                a1=float(ep["actions"][t, 0]),
                a2=float(ep["actions"][t, 1]),
                x=float(ep["positions"][t, 0]),
                y=float(ep["positions"][t, 1]),
                reward=float(ep["rewards"][t]),
            )
            rows.append(row)
    csv_path = write_csv(os.path.join(args.out_dir, "activity.csv"), rows)
    _say(f"activity of {len(episodes)} episodes ({text})\nwrote {png}\nwrote {csv_path}")
    return 0


def _parse_level(text: str, n_levels: int) -> int:
    if text == "high":
        return n_levels - 1
    if text == "low":
        return 0
    level = int(text)
    if not 0 <= level < n_levels:
        raise SystemExit(f"--level must be high, low or 0..{n_levels - 1}")
    return level


def cmd_clamp(args: argparse.Namespace) -> int:
    model = load_model(args.model)
    if getattr(model.policy, "rnn_type", "mtsrnn") != "mtsrnn":
        raise SystemExit("clamping needs an MTSRNN model")
    level = _parse_level(args.level, model.policy.core.n_levels)
    env_kwargs = _env_kwargs(args)
    if args.recording:
        rec = EpisodeRecording.load(args.recording)
    else:
        _say(f"recording {args.record_episodes} episodes for the clamp states ...")
        rec = record_episodes(
            model, env_kwargs, args.record_episodes, seed=args.seed, deterministic=args.deterministic
        )
    env_kwargs.setdefault("sequence", rec.sequence)
    chosen, text = choose(rec, args.select, args.last, 1, allow_all=False, every=args.every)
    if chosen.n_episodes == 0:
        raise SystemExit(f"no completed episodes to average the clamp states over: {text}")
    # `chosen` holds successful or completed episodes only, so "completed" keeps them all
    c_avg, u_avg, n_avg, _ = clamping.average_segment_states(chosen, level, "completed")
    text = f"{n_avg} episodes: {text}"
    scenes = clamping.make_scenes(args.episodes, seed=args.scene_seed, env_kwargs=env_kwargs)
    rows, recordings = clamping.run_clamp_experiment(
        model,
        c_avg,
        u_avg,
        level,
        scenes,
        env_kwargs,
        seed=args.scene_seed,
        deterministic=args.deterministic,
        max_steps=args.max_steps,
    )
    out = args.out_dir
    level_name = rec.level_name(level)
    for row in rows:
        row["clamp_states_from"] = text
    files = [write_csv(os.path.join(out, "clamp_summary.csv"), rows)]
    states_path = os.path.join(out, "clamp_states.npz")
    os.makedirs(out, exist_ok=True)
    np.savez(
        states_path,
        c=c_avg.astype(np.float32),
        u=u_avg.astype(np.float32),
        level=np.int64(level),
        sequence=np.array(rec.sequence),
        n_episodes=np.int64(n_avg),
    )
    files.append(states_path)
    for k, r in enumerate(recordings):
        files.append(r.save(os.path.join(out, f"clamp_episodes_{k}.npz")))
    title = (
        f"{level_name.capitalize()} level (c, u) clamped to its mean at the middle of each sub-goal segment "
        f"(rows; from {n_avg} episodes), same start scenes (columns); faint: after the first target touched"
    )
    files.insert(
        0,
        plots.plot_clamp_grid(
            recordings,
            rows,
            os.path.join(out, "clamp_trajectories.png"),
            args.scenes,
            title,
            radius=float(env_kwargs.get("target_radius", plots.TARGET_RADIUS)),
        ),
    )
    for row in rows:
        _say(
            f"{row['condition']:<28} first target = clamp target in "
            f"{100 * row['fraction_first_is_target']:5.1f}% "
            f"of {row['n_episodes']} (R {row['fraction_first_R']:.2f}, G {row['fraction_first_G']:.2f}, "
            f"B {row['fraction_first_B']:.2f}, none {row['fraction_first_none']:.2f}); "
            f"most time near it in {100 * row['fraction_dwell_is_target']:5.1f}%"
        )
    _say("wrote " + "\nwrote ".join(files))
    return 0


# ----- parser ------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_remaster.analysis",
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
    import torch as th

    th.set_num_threads(1)
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
