"""
Figures of the analyses: Figure 3a (activity), 3b (PCA), 5 (clamping), a Table 1 chart. Figures are
built with ``matplotlib.figure.Figure`` and written to files: no pyplot, no window, and the
caller's matplotlib backend is left alone.
"""

from __future__ import annotations

import math
import os
import textwrap
from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib
import numpy as np
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Rectangle

from remaster_lab.analysis.clamping import first_target_reached
from remaster_lab.analysis.recording import EpisodeRecording, env_geometry
from sb3_remaster.envs import COLOUR_NAMES, COLOURS, RENDER_COLOURS

#: Target colours as the env renders them (``RENDER_COLOURS``), as matplotlib colours.
TARGET_COLOURS = {letter: "#{:02x}{:02x}{:02x}".format(*rgb) for letter, rgb in RENDER_COLOURS.items()}
TARGET_NAMES = COLOUR_NAMES


def _subplots(*args: Any, figsize: tuple[float, float], **kwargs: Any) -> tuple[Figure, Any]:
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*args, **kwargs)


def _title(fig: Any, text: str, width_inches: float) -> None:
    fig.suptitle(textwrap.fill(text, max(40, int(width_inches * 11))))


def _save(fig: Any, path: str) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    return path


def shade(colour: str, amount: float) -> tuple[float, float, float]:
    """``colour`` mixed with white: amount 1 is the full colour, 0 white."""
    rgb = np.asarray(to_rgb(colour))
    return tuple(1.0 - float(amount) * (1.0 - rgb))  # type: ignore[return-value]


def draw_field(
    ax: Any,
    targets: np.ndarray,
    sequence: str,
    field: float | None = None,
    reached: Sequence[int] = (),
    radius: float | None = None,
) -> None:
    """The walled field and the three targets (filled circles, numbered by their place in the sequence).

    :param field: Side of the field; ``radius``: of the targets (default: the env's).
    """
    if field is None or radius is None:
        geometry = env_geometry()
        field = geometry["field_size"] if field is None else field
        radius = geometry["target_radius"] if radius is None else radius
    ax.add_patch(Rectangle((0, 0), field, field, fill=False, lw=1.2, ec="#3c3c3c"))
    for i, colour in enumerate(COLOURS):
        x, y = targets[i]
        ax.add_patch(Circle((x, y), radius, color=TARGET_COLOURS[colour], alpha=0.85, zorder=3))
        if colour in sequence:
            ax.annotate(
                str(sequence.index(colour) + 1),
                (x, y),
                xytext=(6, 6),
                textcoords="offset points",
                fontsize=7,
                color=TARGET_COLOURS[colour],
                zorder=4,
            )
    ax.set_aspect("equal")


def draw_trajectory(
    ax: Any,
    positions: np.ndarray,
    colour: str = "#303030",
    zoom: bool = True,
    targets: np.ndarray | None = None,
    field: float | None = None,
) -> None:
    """The robot's path and its start; ``zoom``: the view around it (and ``targets``), else the
    whole field (side ``field``, default the env's)."""
    if field is None:
        field = env_geometry()["field_size"]
    ax.plot(positions[:, 0], positions[:, 1], "-", color=colour, lw=1.0, zorder=2)
    ax.plot(positions[0, 0], positions[0, 1], "s", color="black", ms=6, zorder=5)
    if zoom:
        pts = positions if targets is None else np.concatenate([positions, targets])
        lo, hi = pts.min(axis=0) - 1.0, pts.max(axis=0) + 1.0
        centre, half = (lo + hi) / 2, max(hi - lo) / 2
        ax.set_xlim(max(centre[0] - half, -0.5), min(centre[0] + half, field + 0.5))
        ax.set_ylim(max(centre[1] - half, -0.5), min(centre[1] + half, field + 0.5))
    else:
        ax.set_xlim(-0.5, field + 0.5)
        ax.set_ylim(-0.5, field + 0.5)


def target_legend_handles(
    sequence: str, label: str = "{name} target ({position})", start_label: str = "start", size: float = 8
) -> list[Any]:
    """Legend markers of the sequence's targets (``label`` formats ``name`` and 1-based ``position``)
    and of the episode start."""
    handles = [
        Line2D([], [], marker="o", ls="", color=TARGET_COLOURS[c], ms=size,
               label=label.format(name=TARGET_NAMES[c], position=k + 1))
        for k, c in enumerate(sequence)
    ]
    handles.append(Line2D([], [], marker="s", ls="", color="black", ms=size - 2, label=start_label))
    return handles


# ----- Figure 3a -----------------------------------------------------------------------------------
def plot_activity(
    recording: EpisodeRecording,
    episodes: Sequence[int],
    path: str,
    n_neurons: int = 7,
    title: str = "",
    neurons: Mapping[int, Sequence[int]] | None = None,
) -> str:
    """
    Figure 3a: per episode (columns), the first ``n_neurons`` outputs c of every level (high level
    first), the wheel actions, and the trajectory with the targets; dashed lines mark the reaches.

    :param neurons: Per level, the neuron indices to show instead of the first ``n_neurons``.
    """
    n_levels = recording.n_levels
    if neurons is None:
        neurons = {
            level: list(range(min(n_neurons, recording.c[level].shape[1]))) for level in range(n_levels)
        }
    n_rows = n_levels + 2
    n_cols = max(1, len(episodes))
    fig, axes = _subplots(
        n_rows,
        n_cols,
        figsize=(4.2 * n_cols, 2.3 * (n_rows - 1) + 4.0),
        squeeze=False,
        gridspec_kw={"height_ratios": [1.0] * (n_rows - 1) + [1.8]},
    )
    neuron_colours = matplotlib.colormaps["tab10"](np.arange(10))
    seq = recording.sequence
    for col, e in enumerate(episodes):
        ep = recording.episode(e)
        length = len(ep["rewards"])
        steps = np.arange(length)
        reaches = [r for r in ep["reach_steps"] if r >= 0]
        for row, level in enumerate(reversed(range(n_levels))):
            ax = axes[row, col]
            for i, k in enumerate(neurons[level]):
                ax.plot(
                    steps, ep["c"][level][:, k], color=neuron_colours[i % 10], lw=1.2, label=f"neuron {k + 1}"
                )
            ax.set_ylim(-1.05, 1.05)
            ax.set_ylabel(f"c ({recording.level_name(level)} level)" if n_levels > 1 else "h (LSTM)")
            if row == 0:
                status = (
                    "success"
                    if ep["success"]
                    else ("completed" if min(ep["reach_steps"]) >= 0 else "not completed")
                )
                ax.set_title(f"episode {ep['episode_index']} ({length} steps, {status})", fontsize=10)
        ax = axes[n_levels, col]
        ax.plot(steps, ep["actions"][:, 0], color="#444444", lw=1.3, label="a1 (right wheel)")
        ax.plot(steps, ep["actions"][:, 1], color="#d08a00", lw=1.3, label="a2 (left wheel)")
        ax.set_ylabel("wheel action")
        ax.set_xlabel("step")
        for row in range(n_levels + 1):
            for k, r in enumerate(reaches):
                axes[row, col].axvline(r, ls="--", lw=1.0, color=TARGET_COLOURS[seq[k]])
            axes[row, col].set_xlim(-0.5, max(length - 0.5, 1))
        ax = axes[n_levels + 1, col]
        draw_field(ax, ep["targets"], seq, recording.field_size, radius=recording.target_radius)
        draw_trajectory(ax, ep["positions"], targets=ep["targets"], field=recording.field_size)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
    for row in range(n_levels):
        axes[row, n_cols - 1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    axes[n_levels, n_cols - 1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    axes[n_levels + 1, n_cols - 1].legend(
        handles=target_legend_handles(seq), fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0)
    )
    _title(
        fig,
        title
        or f"Activity of the first {n_neurons} neurons per level (sequence {seq}); dashed: target reached",
        fig.get_size_inches()[0] + 1.5,
    )
    fig.tight_layout()
    return _save(fig, path)


# ----- Figure 3b -----------------------------------------------------------------------------------
def pca(data: np.ndarray, n_components: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Principal components of rows of ``data``: (projections, components, explained variance ratio, mean)."""
    data = np.asarray(data, dtype=np.float64)
    mean = data.mean(axis=0)
    centred = data - mean
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    var = s**2
    ratio = var / var.sum() if var.sum() > 0 else np.zeros_like(var)
    k = min(n_components, vt.shape[0])
    comps = vt[:k]
    # A fixed sign (largest loading positive) so reruns give the same orientation
    signs = np.sign(comps[np.arange(k), np.argmax(np.abs(comps), axis=1)])
    comps = comps * np.where(signs == 0, 1.0, signs)[:, None]
    return centred @ comps.T, comps, ratio[:k], mean


def closeness_to_subgoal(recording: EpisodeRecording, episode: int) -> np.ndarray:
    """Per step, 1 - d / d_max of the distance d to the pursued target within its segment (1: at it)."""
    goal = recording.subgoal_index(episode)
    dist = recording.subgoal_distance(episode)
    out = np.zeros(len(goal))
    for k in np.unique(goal):
        mask = goal == k
        d = dist[mask]
        top = np.nanmax(d) if np.any(np.isfinite(d)) else np.nan
        out[mask] = 0.0 if not np.isfinite(top) or top <= 0 else np.clip(1.0 - d / top, 0.0, 1.0)
    return out


def pca_rows(
    recording: EpisodeRecording,
) -> tuple[dict[int, tuple[np.ndarray, np.ndarray]], list[dict[str, Any]]]:
    """PCA of every level's c over all steps of the recording; per level (projections, ratio) and CSV rows."""
    per_level = {}
    for level in range(recording.n_levels):
        proj, _, ratio, _ = pca(recording.c[level], 2)
        if proj.shape[1] < 2:
            proj = np.concatenate([proj, np.zeros((len(proj), 2 - proj.shape[1]))], axis=1)
            ratio = np.concatenate([ratio, np.zeros(2 - len(ratio))])
        per_level[level] = (proj, ratio)
    rows = []
    seq = recording.sequence
    for e in range(recording.n_episodes):
        goal = recording.subgoal_index(e)
        close = closeness_to_subgoal(recording, e)
        dist = recording.subgoal_distance(e)
        for t, row_index in enumerate(range(*recording.steps(e).indices(len(recording.rewards)))):
            row = {
                "episode": int(recording.episode_index[e]),
                "step": t,
                "subgoal": seq[goal[t]] if goal[t] < len(seq) else "done",
                "distance_to_subgoal": float(dist[t]),
                "closeness": float(close[t]),
            }
            for level in range(recording.n_levels):
                name = recording.level_name(level).replace(" ", "_")
                row[f"{name}_pc1"] = float(per_level[level][0][row_index, 0])
                row[f"{name}_pc2"] = float(per_level[level][0][row_index, 1])
            rows.append(row)
    return per_level, rows


def plot_pca(recording: EpisodeRecording, path: str, title: str = "") -> tuple[str, list[dict[str, Any]]]:
    """
    Figure 3b: PCA of c of each level (high level first) over the recording's steps; colour = the
    target being pursued, deeper = closer to it; each episode's points are linked by a black line.
    """
    per_level, rows = pca_rows(recording)
    seq = recording.sequence
    n_levels = recording.n_levels
    fig, axes = _subplots(1, n_levels, figsize=(5.6 * n_levels, 5.0), squeeze=False)
    for col, level in enumerate(reversed(range(n_levels))):
        ax = axes[0, col]
        proj, ratio = per_level[level]
        for e in range(recording.n_episodes):
            s = recording.steps(e)
            pts = proj[s]
            goal = recording.subgoal_index(e)
            close = closeness_to_subgoal(recording, e)
            colours = [
                shade(TARGET_COLOURS[seq[min(g, len(seq) - 1)]], 0.2 + 0.8 * c) for g, c in zip(goal, close)
            ]
            ax.plot(pts[:, 0], pts[:, 1], "-", color="black", lw=0.5, alpha=0.6, zorder=1)
            ax.scatter(pts[:, 0], pts[:, 1], c=colours, s=22, edgecolors="none", zorder=2)
            ax.plot(pts[0, 0], pts[0, 1], "s", color="black", ms=4, zorder=3)
        ax.set_xlabel(f"PC1 ({100 * ratio[0]:.0f}% of variance)")
        ax.set_ylabel(f"PC2 ({100 * ratio[1]:.0f}% of variance)")
        name = recording.level_name(level)
        ax.set_title(f"{name} level" if n_levels > 1 else "LSTM output h")
    handles = target_legend_handles(seq, label="approaching {name} ({position})", start_label="episode start", size=7)
    handles.insert(
        len(seq),
        Line2D([], [], marker="o", ls="", color=shade(TARGET_COLOURS[seq[0]], 0.25), ms=7, label="paler: farther"),
    )
    handles.append(Line2D([], [], color="black", lw=0.8, label="one episode"))
    axes[0, n_levels - 1].legend(handles=handles, fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    _title(
        fig,
        title or f"PCA of the RNN outputs c (sequence {seq}, {recording.n_episodes} episodes)",
        fig.get_size_inches()[0] + 2,
    )
    fig.tight_layout()
    return _save(fig, path), rows


# ----- Figure 5 ------------------------------------------------------------------------------------
def plot_clamp_grid(
    recordings: Sequence[EpisodeRecording],
    rows: Sequence[Mapping[str, Any]],
    path: str,
    n_scenes: int = 5,
    title: str = "",
    radius: float | None = None,
) -> str:
    """Figure 5: rows = clamp conditions, columns = the same start scenes; trajectory and targets per
    cell. ``radius``: that of reaching a target (default: the recordings' env's)."""
    n_rows = len(recordings)
    n_cols = max(1, min(n_scenes, min(r.n_episodes for r in recordings)))
    fig, axes = _subplots(n_rows, n_cols, figsize=(2.6 * n_cols + 1.0, 2.6 * n_rows + 0.6), squeeze=False)
    # One view per column (scene), the same in every row: all its trajectories and the targets
    views = []
    for j in range(n_cols):
        pts = np.concatenate(
            [r.positions[r.position_steps(j)] for r in recordings] + [recordings[0].targets[j]]
        )
        lo, hi = pts.min(axis=0) - 0.8, pts.max(axis=0) + 0.8
        centre, half = (lo + hi) / 2, max(max(hi - lo) / 2, 2.0)
        views.append((centre, half))
    for i, (rec, row) in enumerate(zip(recordings, rows)):
        seq = rec.sequence
        for j in range(n_cols):
            ax = axes[i, j]
            ep = rec.episode(j)
            draw_field(ax, ep["targets"], seq, rec.field_size, radius=rec.target_radius)
            first, step = first_target_reached(
                ep["positions"], ep["targets"], rec.target_radius if radius is None else radius
            )
            # Solid up to the first target touched, faint afterwards
            cut = len(ep["positions"]) if step < 0 else step + 1
            ax.plot(
                ep["positions"][cut - 1 :, 0],
                ep["positions"][cut - 1 :, 1],
                "-",
                color="#303030",
                lw=0.8,
                alpha=0.25,
            )
            draw_trajectory(ax, ep["positions"][:cut], colour="#303030", zoom=False, field=rec.field_size)
            centre, half = views[j]
            ax.set_xlim(centre[0] - half, centre[0] + half)
            ax.set_ylim(centre[1] - half, centre[1] + half)
            label = f"first: {first}" + (f" (step {step})" if step > 0 else "")
            ax.text(
                0.03,
                0.97,
                label,
                transform=ax.transAxes,
                fontsize=7,
                va="top",
                color=TARGET_COLOURS.get(first, "black"),
            )
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(f"scene {j + 1}", fontsize=9)
            if j == 0:
                target = row["clamp_target"]
                ax.set_ylabel(
                    f"{row['condition']}\n{TARGET_NAMES[target]}: first touched "
                    f"{100 * row['fraction_first_is_target']:.0f}%,\nmost time near "
                    f"{100 * row.get('fraction_dwell_is_target', math.nan):.0f}%",
                    fontsize=8,
                    color=TARGET_COLOURS[target] if row["clamped_level"] != "none" else "black",
                )
    level = next((r["clamped_level"] for r in rows if r["clamped_level"] != "none"), "high")
    fig.legend(
        handles=target_legend_handles(recordings[0].sequence),
        loc="lower center",
        ncol=4,
        fontsize=8,
        bbox_to_anchor=(0.5, -0.01),
    )
    _title(
        fig,
        title or f"Trajectories with the {level} level clamped (rows) from the same start scenes (columns)",
        fig.get_size_inches()[0],
    )
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    return _save(fig, path)


# ----- Table 1 chart ---------------------------------------------------------------------------
def plot_consistency(table: Sequence[Mapping[str, Any]], path: str, title: str = "") -> str:
    """Bars of the consistency (mean ± std over agents) per variant and level and phase; x: the paper."""

    def label_of(r: Mapping[str, Any]) -> str:
        return r["variant"] if r["level"] == "single" else f"{r['variant']} ({r['level']})"

    labels = list(dict.fromkeys(label_of(r) for r in table))
    phases = list(dict.fromkeys(str(r["phase"]) for r in table))
    fig, ax = _subplots(figsize=(max(5.0, 1.0 * len(labels) * max(1, len(phases)) + 2.0), 4.2))
    width = 0.8 / max(1, len(phases))
    cmap = matplotlib.colormaps["Set2"]
    used: set[str] = set()

    def once(name: str) -> str | None:
        if name in used:
            return None
        used.add(name)
        return name

    for r in table:
        p = phases.index(str(r["phase"]))
        x = labels.index(label_of(r)) + (p - (len(phases) - 1) / 2) * width
        mean = r["mean"] if np.isfinite(r["mean"]) else 0.0
        std = r["std"] if np.isfinite(r["std"]) else 0.0
        ax.bar(
            x,
            mean,
            width * 0.9,
            yerr=std,
            color=cmap(p % 8),
            capsize=3,
            label=once(f"ours, phase {r['phase']}"),
        )
        if np.isfinite(r.get("paper_mean", np.nan)):
            ax.errorbar(
                x,
                r["paper_mean"],
                yerr=r["paper_std"],
                fmt="x",
                color="black",
                ms=7,
                capsize=2,
                label=once("paper, Table 1 (mean ± std)"),
            )
    ax.set_xticks(range(len(labels)))
    ax.set_xticklabels(labels, rotation=15, ha="right", fontsize=8)
    ax.set_ylabel("consistency (mean cosine similarity)")
    ax.set_ylim(min(0.0, ax.get_ylim()[0]), 1.05)
    ax.axhline(0, color="grey", lw=0.5)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(title or "Consistency in representing sub-goals (mean ± std over agents)")
    fig.tight_layout()
    return _save(fig, path)
