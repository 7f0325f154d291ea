"""
The analyses as functions, one per command of ``python -m remaster_lab.analysis``: each writes its
files and returns what it found as a dataclass (the command line, ``__main__.py``, prints it).

Every analysis that reads episodes takes either recorded episodes (``.npz`` from :func:`record` or
``RecordEpisodesCallback``) or a saved model (``.zip``), which is then recorded first as a
:class:`Rollout` says. Progress messages go to ``say`` (default: nowhere).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from remaster_lab.analysis import clamping, plots
from remaster_lab.analysis import consistency as consistency_
from remaster_lab.analysis.recording import EpisodeRecording, can_clamp, record_episodes
from remaster_lab.reporting.tables import write_csv
from sb3_remaster import ReMASTER

Say = Callable[[str], None]

#: Significant digits of the floats in the analyses' CSV files.
CSV_DIGITS = 6


class AnalysisError(ValueError):
    """An analysis that cannot run on its input (the command line exits with the message)."""


def _quiet(text: str) -> None:
    pass


def _write_csv(path: str, rows: Sequence[Mapping[str, Any]]) -> str:
    return write_csv(path, rows, digits=CSV_DIGITS)


def load_model(path: str) -> Any:
    """A saved ReMASTER model, on the CPU."""
    return ReMASTER.load(path, device="cpu")


@dataclass(frozen=True)
class Rollout:
    """How a saved model given as an input is recorded (:func:`record_episodes`)."""

    #: Episodes to record.
    episodes: int = 100
    #: Seed of the first scene and of the noise.
    seed: int = 0
    #: Arguments of the env, with its ``sequence`` (default RGB).
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    #: The policy mean, without action or neuronal noise.
    deterministic: bool = False
    #: Labels of the recording (``variant``, ``phase``, ``agent``); the agent defaults to the file name.
    meta: Mapping[str, Any] = field(default_factory=dict)


def roll_out(model_path: str, rollout: Rollout, max_steps: int | None = None) -> EpisodeRecording:
    """Record ``rollout.episodes`` episodes of a saved model, labelled with its file name as the agent."""
    meta = dict(rollout.meta)
    meta.setdefault("agent", os.path.splitext(os.path.basename(model_path))[0])
    return record_episodes(
        load_model(model_path),
        dict(rollout.env_kwargs),
        rollout.episodes,
        seed=rollout.seed,
        deterministic=rollout.deterministic,
        max_steps=max_steps,
        meta=meta,
    )


def load_input(path: str, rollout: Rollout | None = None, say: Say | None = None) -> EpisodeRecording:
    """Recorded episodes from a ``.npz``, or recorded now from a saved model (``.zip``)."""
    if path.endswith(".npz"):
        return EpisodeRecording.load(path)
    rollout = rollout or Rollout()
    if not os.path.exists(path) and os.path.exists(path + ".zip"):
        path += ".zip"
    (say or _quiet)(f"recording {rollout.episodes} episodes of {path} (seed {rollout.seed}) ...")
    return roll_out(path, rollout)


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


def _wrote(files: Sequence[str]) -> str:
    return "wrote " + "\nwrote ".join(files)


# ----- record ------------------------------------------------------------------------------------
@dataclass
class RecordResult:
    """The recorded episodes and the files written: the ``.npz`` and its per-episode ``.csv``."""

    recording: EpisodeRecording
    path: str
    csv_path: str

    def summary(self) -> str:
        rec = self.recording
        return (
            f"recorded {rec.n_episodes} episodes of {rec.sequence}: success rate {rec.success.mean():.2f}, "
            f"completed {rec.completed.mean():.2f}, mean length {rec.lengths.mean():.1f}\n"
            f"  action std {rec.meta['action_std']:.3g}, neuronal noise x{rec.meta['noise_multiplier']:.3g}\n"
            + _wrote([self.path, self.csv_path])
        )


def record(
    model_path: str, out: str, rollout: Rollout | None = None, max_steps: int | None = None
) -> RecordResult:
    """Roll out a saved model and write its episodes (``out``, ``.npz``) and a per-episode CSV
    (length, success, return and reach steps)."""
    rec = roll_out(model_path, rollout or Rollout(), max_steps)
    path = rec.save(out)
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
    csv_path = _write_csv(path[: -len(".npz")] + "_episodes.csv", rows)
    return RecordResult(rec, path, csv_path)


# ----- consistency -------------------------------------------------------------------------------
@dataclass
class ConsistencyResult:
    """Consistency per input and level (``per_agent``), the table over agents (``table``, with the
    paper's values), the table in the layout of the paper's Table 1 and the files written."""

    per_agent: list[dict[str, Any]]
    table: list[dict[str, Any]]
    markdown: str
    files: list[str]

    def summary(self) -> str:
        return self.markdown + "\n" + _wrote(self.files)


def consistency(
    inputs: Sequence[str],
    out_dir: str = "analysis",
    rollout: Rollout | None = None,
    select: str = "auto",
    last: int | None = None,
    every: int | None = None,
    steps: int = consistency_.N_NORMALISED_STEPS,
    center: bool = False,
    say: Say | None = None,
) -> ConsistencyResult:
    """
    Consistency in representing sub-goals (Table 1) of every input (one agent each), and its mean
    and std over agents per variant, level and phase; writes ``consistency_per_agent.csv``,
    ``consistency_table.csv``, ``consistency_table.md`` and ``consistency.png`` into ``out_dir``.

    :param select: ``successful``, ``completed`` or ``auto`` (successful, completed where fewer
        than 2 are).
    :param steps: Normalised steps (30: reaches at 10, 20, 30).
    :param center: Subtract each profile's mean (Pearson) instead of the raw cosine.
    """
    say = say or _quiet
    if select == "all":
        raise AnalysisError("consistency needs completed episodes: --select successful, completed or auto")
    per_agent = []
    for path in inputs:
        rec = load_input(path, rollout, say)
        chosen_select = select
        if select == "auto":
            chosen_select = (
                "successful" if rec.select("successful", last, every)[0].n_episodes >= 2 else "completed"
            )
        result = consistency_.recording_consistency(
            rec, chosen_select, last, steps, center=center, every=every
        )
        fallback = select == "auto" and chosen_select != "successful"
        note = result["selection"] + (" (fallback: fewer than 2 successful)" if fallback else "")
        levels = result["levels"]
        for level_name, value in levels.items():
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
        say(f"{path}: " + ", ".join(f"{k} {v:.3f}" for k, v in levels.items()) + f"  [{note}]")
    table = consistency_.build_table(per_agent)
    files = [
        _write_csv(os.path.join(out_dir, "consistency_per_agent.csv"), per_agent),
        _write_csv(os.path.join(out_dir, "consistency_table.csv"), table),
    ]
    markdown = consistency_.table_markdown(table, center=center)
    md_path = os.path.join(out_dir, "consistency_table.md")
    with open(md_path, "w") as handle:
        handle.write(markdown)
    files.append(md_path)
    files.append(plots.plot_consistency(table, os.path.join(out_dir, "consistency.png")))
    return ConsistencyResult(per_agent, table, markdown, files)


# ----- PCA and activity --------------------------------------------------------------------------
def _chosen_for_plot(
    path: str, rollout: Rollout | None, select: str, last: int | None, every: int | None, minimum: int,
    what: str, say: Say | None,
) -> tuple[EpisodeRecording, EpisodeRecording, str]:
    """The input's recording and its episodes chosen by ``select/last/every`` (all allowed)."""
    rec = load_input(path, rollout, say)
    chosen, text = choose(rec, select, last, minimum, allow_all=True, every=every)
    if chosen.n_episodes == 0:
        raise AnalysisError(f"no episodes to {what}: {text}")
    return rec, chosen, text


@dataclass
class PcaResult:
    """PCA of every level's c: the figure, the per-step projections (``pca.csv``) and each level's
    explained variance (``pca_variance.csv``) of the episodes used."""

    png: str
    csv_path: str
    variance_path: str
    rows: list[dict[str, Any]]
    variance_rows: list[dict[str, Any]]
    n_episodes: int
    selection: str

    def summary(self) -> str:
        return f"PCA on {self.n_episodes} episodes ({self.selection})\n" + _wrote(
            [self.png, self.csv_path, self.variance_path]
        )


def pca(
    input: str,
    out_dir: str = "analysis",
    rollout: Rollout | None = None,
    episodes: int = 10,
    select: str = "auto",
    last: int | None = None,
    every: int | None = None,
    say: Say | None = None,
) -> PcaResult:
    """PCA of c per level, coloured by sub-goal (Figure 3b), of the last ``episodes`` selected
    episodes; writes ``pca.png``, ``pca.csv`` and ``pca_variance.csv``."""
    rec, chosen, text = _chosen_for_plot(input, rollout, select, last, every, episodes, "analyse", say)
    chosen = chosen.subset(np.arange(max(0, chosen.n_episodes - episodes), chosen.n_episodes))
    title = f"PCA of c, {chosen.n_episodes} episodes (sequence {rec.sequence}; {text})"
    png, rows = plots.plot_pca(chosen, os.path.join(out_dir, "pca.png"), title=title)
    csv_path = _write_csv(os.path.join(out_dir, "pca.csv"), rows)
    per_level, _ = plots.pca_rows(chosen)
    variance_rows = [
        {
            "level": chosen.level_name(level),
            "pc1_variance_ratio": float(r[0]),
            "pc2_variance_ratio": float(r[1]),
            "selection": text,
        }
        for level, (_, r) in per_level.items()
    ]
    variance_path = _write_csv(os.path.join(out_dir, "pca_variance.csv"), variance_rows)
    return PcaResult(png, csv_path, variance_path, rows, variance_rows, chosen.n_episodes, text)


@dataclass
class ActivityResult:
    """The activity figure and its data (``activity.csv``): the episodes shown (indices into the
    selection) and the neurons shown per level."""

    png: str
    csv_path: str
    episodes: list[int]
    neurons: dict[int, list[int]]
    selection: str

    def summary(self) -> str:
        shown = f"activity of {len(self.episodes)} episodes ({self.selection})\n"
        return shown + _wrote([self.png, self.csv_path])


def activity(
    input: str,
    out_dir: str = "analysis",
    rollout: Rollout | None = None,
    episodes: int = 3,
    neurons: int = 7,
    pick: str = "first",
    select: str = "auto",
    last: int | None = None,
    every: int | None = None,
    say: Say | None = None,
) -> ActivityResult:
    """
    Neuron outputs, wheel actions and trajectories of the last ``episodes`` selected episodes
    (Figure 3a); writes ``activity.png`` and ``activity.csv``.

    :param neurons: Neurons shown per level.
    :param pick: ``first`` (the first N, the paper) or ``variable`` (the N most variable over the
        episodes shown).
    """
    rec, chosen, text = _chosen_for_plot(input, rollout, select, last, every, episodes, "show", say)
    shown_episodes = list(range(max(0, chosen.n_episodes - episodes), chosen.n_episodes))
    shown = chosen.subset(shown_episodes)
    picked = {}
    for level in range(chosen.n_levels):
        size = chosen.c[level].shape[1]
        if pick == "variable":  # the most variable over the episodes shown (saturated units say little)
            order = np.argsort(-shown.c[level].std(axis=0), kind="stable")
            picked[level] = sorted(order[:neurons].tolist())
        else:
            picked[level] = list(range(min(neurons, size)))
    which = "first" if pick == "first" else "most variable"
    title = (
        f"Activity of the {which} {neurons} neurons per level (sequence {rec.sequence}; {text}); "
        "dashed: target reached"
    )
    png = plots.plot_activity(
        chosen, shown_episodes, os.path.join(out_dir, "activity.png"), neurons, title, neurons=picked
    )
    rows = []
    for e in shown_episodes:
        ep = chosen.episode(e)
        for t in range(len(ep["rewards"])):
            row: dict[str, Any] = {"episode": ep["episode_index"], "step": t}
            for level in range(chosen.n_levels):
                name = chosen.level_name(level).replace(" ", "_")
                for k in picked[level]:
                    row[f"{name}_c{k + 1}"] = float(ep["c"][level][t, k])
            row.update(
                a1=float(ep["actions"][t, 0]),
                a2=float(ep["actions"][t, 1]),
                x=float(ep["positions"][t, 0]),
                y=float(ep["positions"][t, 1]),
                reward=float(ep["rewards"][t]),
            )
            rows.append(row)
    csv_path = _write_csv(os.path.join(out_dir, "activity.csv"), rows)
    return ActivityResult(png, csv_path, shown_episodes, picked, text)


# ----- clamp -------------------------------------------------------------------------------------
def parse_level(text: str, n_levels: int) -> int:
    """A level given as ``high``, ``low`` or its index (0 = low)."""
    if text == "high":
        return n_levels - 1
    if text == "low":
        return 0
    level = int(text)
    if not 0 <= level < n_levels:
        raise AnalysisError(f"--level must be high, low or 0..{n_levels - 1}")
    return level


@dataclass
class ClampResult:
    """
    The clamping of one level: its states (``c``, ``u``: one row per sub-goal segment, averaged
    over ``n_episodes``), one summary row per condition (``clamp_summary.csv``), the recordings of
    the conditions and the files written (the figure first).
    """

    level: int
    c: np.ndarray
    u: np.ndarray
    n_episodes: int
    rows: list[dict[str, Any]]
    recordings: list[EpisodeRecording]
    files: list[str]

    def summary_lines(self) -> list[str]:
        lines = [
            f"{row['condition']:<28} first target = clamp target in "
            f"{100 * row['fraction_first_is_target']:5.1f}% "
            f"of {row['n_episodes']} (R {row['fraction_first_R']:.2f}, G {row['fraction_first_G']:.2f}, "
            f"B {row['fraction_first_B']:.2f}, none {row['fraction_first_none']:.2f}); "
            f"most time near it in {100 * row['fraction_dwell_is_target']:5.1f}%"
            for row in self.rows
        ]
        return lines + [_wrote(self.files)]

    def report(self, say: Say) -> None:
        for line in self.summary_lines():
            say(line)


def clamp(
    model_path: str,
    level: str = "high",
    out_dir: str = "analysis",
    env_kwargs: Mapping[str, Any] | None = None,
    recording: str | None = None,
    record_episodes: int = 100,
    seed: int = 0,
    deterministic: bool = False,
    select: str = "auto",
    last: int | None = None,
    every: int | None = None,
    episodes: int = 50,
    scenes: int = 5,
    scene_seed: int = 10_000,
    max_steps: int | None = None,
    say: Say | None = None,
) -> ClampResult:
    """
    Hold a level at its mean (c, u) at the middle of each sub-goal segment (Figure 5) and see which
    target the agent pursues; writes ``clamp_trajectories.png``, ``clamp_summary.csv``,
    ``clamp_states.npz`` and the clamped episodes (``clamp_episodes_<k>.npz``).

    :param level: ``high``, ``low`` or an index (0 = low).
    :param env_kwargs: Arguments of the env, with its ``sequence`` (default: the recording's).
    :param recording: Episodes (``.npz``) to take the clamp states from; None: record
        ``record_episodes`` now (``seed``, ``deterministic``).
    :param select: The episodes the states are averaged over (``auto``: successful, else completed).
    :param episodes: Start scenes per condition for the fractions (from ``scene_seed`` on).
    :param scenes: Scenes drawn per row of the figure.
    :param max_steps: Cut the clamped episodes after this many steps (default: the env's 128).
    """
    say = say or _quiet
    model = load_model(model_path)
    if not can_clamp(model.policy):
        raise AnalysisError("clamping needs an MTSRNN model (a core whose forward holds levels)")
    level_index = parse_level(level, model.policy.core.n_levels)
    env_kwargs = dict(env_kwargs or {})
    if recording:
        rec = EpisodeRecording.load(recording)
    else:
        say(f"recording {record_episodes} episodes for the clamp states ...")
        rec = _record_for_states(model, env_kwargs, record_episodes, seed, deterministic)
    env_kwargs.setdefault("sequence", rec.sequence)
    chosen, text = choose(rec, select, last, 1, allow_all=False, every=every)
    if chosen.n_episodes == 0:
        raise AnalysisError(f"no completed episodes to average the clamp states over: {text}")
    # `chosen` holds successful or completed episodes only, so "completed" keeps them all
    c_avg, u_avg, n_avg, _ = clamping.average_segment_states(chosen, level_index, "completed")
    text = f"{n_avg} episodes: {text}"
    start_scenes = clamping.make_scenes(episodes, seed=scene_seed, env_kwargs=env_kwargs)
    rows, recordings = clamping.run_clamp_experiment(
        model,
        c_avg,
        u_avg,
        level_index,
        start_scenes,
        env_kwargs,
        seed=scene_seed,
        deterministic=deterministic,
        max_steps=max_steps,
    )
    level_name = rec.level_name(level_index)
    for row in rows:
        row["clamp_states_from"] = text
    files = [_write_csv(os.path.join(out_dir, "clamp_summary.csv"), rows)]
    states_path = os.path.join(out_dir, "clamp_states.npz")
    os.makedirs(out_dir, exist_ok=True)
    np.savez(
        states_path,
        c=c_avg.astype(np.float32),
        u=u_avg.astype(np.float32),
        level=np.int64(level_index),
        sequence=np.array(rec.sequence),
        n_episodes=np.int64(n_avg),
    )
    files.append(states_path)
    for k, r in enumerate(recordings):
        files.append(r.save(os.path.join(out_dir, f"clamp_episodes_{k}.npz")))
    title = (
        f"{level_name.capitalize()} level (c, u) clamped to its mean at the middle of each sub-goal segment "
        f"(rows; from {n_avg} episodes), same start scenes (columns); faint: after the first target touched"
    )
    figure_path = os.path.join(out_dir, "clamp_trajectories.png")
    files.insert(0, plots.plot_clamp_grid(recordings, rows, figure_path, scenes, title))
    return ClampResult(level_index, c_avg, u_avg, n_avg, rows, recordings, files)


def _record_for_states(
    model: Any, env_kwargs: Mapping[str, Any], n_episodes: int, seed: int, deterministic: bool
) -> EpisodeRecording:
    # record_episodes under another name: in clamp() the name is the number of episodes
    return record_episodes(model, env_kwargs, n_episodes, seed=seed, deterministic=deterministic)
