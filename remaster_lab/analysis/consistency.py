"""
Consistency in representing sub-goals (paper appendix "Data Analysis", Table 1).

Every selected episode is resampled to ``n_steps`` (30) normalised steps: ``t_norm = 1`` at the
first step and ``10, 20, 30`` at the steps that reached the first, second and third target, with
linear interpolation in between. For each neuron ``k`` of a level, the cosine similarity of its
30-step profile is taken between every pair of distinct episodes; the level's consistency is the
mean over pairs and neurons.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, TypedDict

import numpy as np

from remaster_lab.analysis.recording import EpisodeRecording
from remaster_lab.experiments.protocol import PAPER_SEQUENCES
from remaster_lab.reporting.tables import format_mean_sem

N_NORMALISED_STEPS = 30

#: The paper's Table 1 (mean, std over agents; last 1,000 episodes of each phase):
#: ``PAPER_TABLE1[(variant, level)][phase - 1]``; the LSTM has one level ("single").
PAPER_TABLE1: dict[tuple[str, str], tuple[tuple[float, float], ...]] = {
    ("ReMASTER", "high"): ((0.95, 0.02), (0.94, 0.03), (0.95, 0.02)),
    ("ReMASTER", "low"): ((0.81, 0.04), (0.80, 0.05), (0.80, 0.05)),
    ("ReMASTER-single V", "high"): ((0.88, 0.06), (0.86, 0.06), (0.86, 0.06)),
    ("ReMASTER-single V", "low"): ((0.77, 0.06), (0.80, 0.04), (0.82, 0.04)),
    ("ReMASTER-det.", "high"): ((0.88, 0.04), (0.79, 0.06), (0.85, 0.04)),
    ("ReMASTER-det.", "low"): ((0.75, 0.05), (0.64, 0.07), (0.71, 0.04)),
    ("LSTM", "single"): ((0.85, 0.20), (0.78, 0.20), (0.54, 0.29)),
}
#: The consecutive relearning task's phase (1-3) of each sequence.
PHASE_SEQUENCES = {sequence: index for index, sequence in enumerate(PAPER_SEQUENCES, start=1)}


def paper_phase(phase: str) -> int | None:
    """Phase number (1-3) of a phase label: ``"RGB"``/``"phase 1"``/``"1"`` -> 1, unknown -> None."""
    label = str(phase).strip()
    if label.upper() in PHASE_SEQUENCES:
        return PHASE_SEQUENCES[label.upper()]
    digits = label.lower().replace("phase", "").strip()
    return int(digits) if digits in ("1", "2", "3") else None


def normalised_time_knots(n_targets: int, n_steps: int = N_NORMALISED_STEPS) -> np.ndarray:
    """Normalised steps of the start and of each reach: ``[1, 10, 20, 30]`` for three targets and 30 steps."""
    if n_targets < 1:
        raise ValueError("need at least one target")
    return np.concatenate([[1.0], np.arange(1, n_targets + 1) * (n_steps / n_targets)])


def normalise_time(
    values: np.ndarray, reach_steps: Sequence[int], n_steps: int = N_NORMALISED_STEPS
) -> np.ndarray:
    """
    Resample an episode's per-step values to ``n_steps`` normalised steps.

    Normalised step ``s`` (1..n_steps) is mapped to the real step ``t(s)`` that interpolates
    linearly between the knots (``t = 0`` at ``s = 1``, ``t = reach_k`` at ``s = knot_k``); the
    values are interpolated linearly at ``t(s)``. Two reaches at the same step (or a reach at step
    0) give a constant stretch, never an error.

    :param values: (T, ...) values at steps 0..T-1.
    :param reach_steps: Step of each reach, increasing, all in [0, T-1].
    :return: (n_steps, ...) values at normalised steps 1..n_steps (row ``s - 1`` is step ``s``).
    """
    values = np.asarray(values, dtype=np.float64)
    reaches = np.asarray(reach_steps, dtype=np.float64).reshape(-1)
    length = values.shape[0]
    if np.any(reaches < 0) or np.any(reaches > length - 1) or np.any(np.diff(reaches) < 0):
        raise ValueError(
            f"reach steps {reach_steps} must be increasing steps within the episode (length {length})"
        )
    knots = normalised_time_knots(len(reaches), n_steps)
    real_time = np.interp(np.arange(1, n_steps + 1), knots, np.concatenate([[0.0], reaches]))
    flat = values.reshape(length, -1)
    steps = np.arange(length, dtype=np.float64)
    out = np.stack([np.interp(real_time, steps, flat[:, j]) for j in range(flat.shape[1])], axis=1)
    return out.reshape(n_steps, *values.shape[1:])


def normalised_profiles(
    recording: EpisodeRecording, level: int, n_steps: int = N_NORMALISED_STEPS
) -> np.ndarray:
    """(episodes, neurons, n_steps): time-normalised c of ``level`` in each (completed) episode."""
    if recording.n_episodes == 0:
        return np.zeros((0, recording.c[level].shape[1], n_steps))
    if not np.all(recording.completed):
        raise ValueError("time normalisation needs completed episodes (every target reached)")
    out = [
        normalise_time(recording.c[level][recording.steps(e)], recording.reach_steps[e], n_steps).T
        for e in range(recording.n_episodes)
    ]
    return np.stack(out)


def profile_consistency(
    profiles: np.ndarray, center: bool = False, eps: float = 1e-12
) -> tuple[float, np.ndarray]:
    """
    Mean pairwise cosine similarity of each neuron's profile across episodes, then over neurons.

    With every profile scaled to unit norm, the mean over pairs ``i != j`` of ``v_i . v_j`` is
    ``(|sum_i v_i|^2 - n) / (n (n - 1))``. A profile of (near) zero norm has no direction: it is
    left out of that neuron's pairs (a neuron with fewer than two usable profiles gives NaN and is
    left out of the mean over neurons).

    :param profiles: (episodes, neurons, steps).
    :param center: Subtract each profile's mean first (a Pearson correlation instead of the paper's
        cosine of the raw outputs).
    :return: The consistency (NaN if no neuron has two usable profiles) and the per-neuron values.
    """
    profiles = np.asarray(profiles, dtype=np.float64)
    if profiles.ndim != 3:
        raise ValueError(f"profiles must be (episodes, neurons, steps), got shape {profiles.shape}")
    if center:
        profiles = profiles - profiles.mean(axis=2, keepdims=True)
    norms = np.linalg.norm(profiles, axis=2)  # (E, K)
    usable = norms > eps
    unit = np.where(usable[..., None], profiles / np.where(usable, norms, 1.0)[..., None], 0.0)
    n = usable.sum(axis=0).astype(np.float64)  # (K,)
    total = unit.sum(axis=0)  # (K, steps)
    with np.errstate(invalid="ignore", divide="ignore"):
        per_neuron = (np.sum(total**2, axis=1) - n) / (n * (n - 1))
    per_neuron = np.where(n >= 2, per_neuron, np.nan)
    value = float(np.nanmean(per_neuron)) if np.any(np.isfinite(per_neuron)) else math.nan
    return value, per_neuron


class RecordingConsistency(TypedDict):
    """What ``recording_consistency`` measured."""

    levels: dict[str, float]  # level name -> consistency (NaN with fewer than 2 episodes)
    n_episodes: int  # the episodes selected
    selection: str  # which episodes, in words


def recording_consistency(
    recording: EpisodeRecording,
    select: str = "successful",
    last: int | None = None,
    n_steps: int = N_NORMALISED_STEPS,
    center: bool = False,
    every: int | None = None,
) -> RecordingConsistency:
    """
    Consistency of every level of one recording (one agent).

    :param select: ``"successful"`` (the paper), or ``"completed"`` (every target reached, any
        length), for agents that rarely succeed; incomplete episodes cannot be time-normalised.
    :param last: Only the last ``last`` episode numbers (the paper: 1,000).
    :param every: Only episode numbers divisible by this.
    :return: ``{"levels": {name: value}, "n_episodes": n, "selection": text}``.
    """
    if select not in ("successful", "completed"):
        raise ValueError("consistency needs 'successful' or 'completed' episodes")
    chosen, text = recording.select(select, last, every)
    levels: dict[str, float] = {}
    for level in range(recording.n_levels):
        name = recording.level_name(level)
        if chosen.n_episodes < 2:
            levels[name] = math.nan
        else:
            levels[name] = profile_consistency(normalised_profiles(chosen, level, n_steps), center=center)[0]
    return {"levels": levels, "n_episodes": chosen.n_episodes, "selection": text}


def summarise(values: Sequence[float]) -> tuple[float, float, int]:
    """Mean, sample std (ddof=1; NaN for one agent) and count of the finite values."""
    finite = np.asarray([v for v in values if np.isfinite(v)], dtype=np.float64)
    if len(finite) == 0:
        return math.nan, math.nan, 0
    std = float(np.std(finite, ddof=1)) if len(finite) > 1 else math.nan
    return float(np.mean(finite)), std, len(finite)


def format_mean_std(mean: float, std: float) -> str:
    """``"0.95 ± 0.02"`` (the std left out where there is none, "n/a" without a mean)."""
    return format_mean_sem(mean, std, digits=2, missing="n/a")


def _level_order(level: str) -> int:
    return {"high": 0, "low": 1, "single": 0}.get(level, 2)


def build_table(per_agent: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Mean and std over agents per (variant, level, phase), with the paper's Table 1 value beside it."""
    groups: dict[tuple[str, str, str], list[Mapping[str, Any]]] = {}
    for row in per_agent:
        groups.setdefault((row["variant"], row["level"], row["phase"]), []).append(row)
    table: list[dict[str, Any]] = []
    for (variant, level, phase), rows in groups.items():
        mean, std, n = summarise([float(r["consistency"]) for r in rows])
        number = paper_phase(phase)
        ref = PAPER_TABLE1.get((variant, level))
        paper = ref[number - 1] if ref is not None and number is not None else (math.nan, math.nan)
        table.append(
            {
                "variant": variant,
                "level": level,
                "phase": phase,
                "n_agents": n,
                "mean": mean,
                "std": std,
                "mean_episodes_per_agent": float(np.mean([r["n_episodes"] for r in rows])),
                "paper_mean": paper[0],
                "paper_std": paper[1],
                "paper_phase": number if number is not None else "",
            }
        )
    variants = list(dict.fromkeys(r["variant"] for r in table))
    phases = sorted(
        dict.fromkeys(r["phase"] for r in table), key=lambda p: (paper_phase(p) or 9, p)
    )
    table.sort(
        key=lambda r: (variants.index(r["variant"]), _level_order(r["level"]), phases.index(r["phase"]))
    )
    return table


def table_markdown(table: Sequence[Mapping[str, Any]], center: bool = False) -> str:
    """The layout of the paper's Table 1: one row per variant and level, one column per phase."""
    phases = sorted(
        dict.fromkeys(r["phase"] for r in table), key=lambda p: (paper_phase(p) or 9, p)
    )
    row_keys = list(dict.fromkeys((r["variant"], r["level"]) for r in table))
    header = (
        "| Network | "
        + " | ".join(
            f"{p}" + (f" (paper: phase {paper_phase(p)})" if paper_phase(p) else "")
            for p in phases
        )
        + " |"
    )
    lines = [
        "Consistency of RNN outputs in representing sub-goals"
        + (" (centred profiles)" if center else "")
        + ": ours mean ± std over agents [n agents], paper's Table 1 in brackets.",
        "",
        header,
        "|" + "---|" * (len(phases) + 1),
    ]
    for variant, level in row_keys:
        name = variant if level == "single" else f"{variant} ({level} level)"
        cells = []
        for phase in phases:
            match = [
                r for r in table if r["variant"] == variant and r["level"] == level and r["phase"] == phase
            ]
            if not match:
                cells.append("")
                continue
            r = match[0]
            cell = f"{format_mean_std(r['mean'], r['std'])} [{r['n_agents']}]"
            if np.isfinite(r["paper_mean"]):
                cell += f" (paper {format_mean_std(r['paper_mean'], r['paper_std'])})"
            cells.append(cell)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
