"""
Clamping (paper Section 3, Figure 5): hold one level's (c, u) at the average it had in the middle of
a sub-goal segment, and see which target the agent then pursues.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, cast

import gymnasium as gym
import numpy as np

from remaster_lab.analysis.recording import EpisodeRecording, env_geometry, record_episodes
from sb3_remaster.envs import COLOURS, ENV_ID, SequentialTargetsEnv


def segment_midpoints(reach_steps: Sequence[int]) -> np.ndarray:
    """
    Middle step of each sub-goal segment of a completed episode. Segment 1 runs from step 0 to the
    first reach, segment k from the step after reach k-1 to reach k; its midpoint is
    ``(start + end) // 2``.
    """
    reaches = np.asarray(reach_steps, dtype=np.int64)
    starts = np.concatenate([[0], reaches[:-1] + 1])
    return (starts + reaches) // 2


def average_segment_states(
    recording: EpisodeRecording, level: int, select: str = "successful", last: int | None = None
) -> tuple[np.ndarray, np.ndarray, int, str]:
    """
    Average (c, u) of ``level`` at the midpoint of each sub-goal segment.

    :return: c (n_targets, size), u (n_targets, size), the number of episodes averaged and a
        description of the selection.
    """
    if select not in ("successful", "completed"):
        raise ValueError("segment midpoints need 'successful' or 'completed' episodes")
    chosen, text = recording.select(select, last)
    n_targets = len(recording.sequence)
    size = recording.c[level].shape[1]
    if chosen.n_episodes == 0:
        return np.full((n_targets, size), np.nan), np.full((n_targets, size), np.nan), 0, text
    c_sum = np.zeros((n_targets, size))
    u_sum = np.zeros((n_targets, size))
    for e in range(chosen.n_episodes):
        rows = chosen.episode_offsets[e] + segment_midpoints(chosen.reach_steps[e])
        c_sum += chosen.c[level][rows]
        u_sum += chosen.u[level][rows]
    return c_sum / chosen.n_episodes, u_sum / chosen.n_episodes, chosen.n_episodes, text


def make_scenes(
    n_scenes: int,
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
    min_robot_distance: float | None = None,
) -> list[dict[str, Any]]:
    """
    Start scenes as reset options (``{"robot": (x, y, heading), "targets": {...}}``), sampled by the
    env itself from consecutive seeds, keeping those whose robot starts at least
    ``min_robot_distance`` (default: the target radius + 0.6) from every target, so that the
    first target reached is a choice.
    """
    env = gym.make(ENV_ID, **dict(env_kwargs or {}))
    if min_robot_distance is None:
        min_robot_distance = cast(SequentialTargetsEnv, env.unwrapped).target_radius + 0.6
    scenes: list[dict[str, Any]] = []
    s = seed
    try:
        while len(scenes) < n_scenes:
            _, info = env.reset(seed=s)
            s += 1
            robot = np.asarray(info["robot_position"])
            targets = info["target_positions"]
            if min(np.linalg.norm(robot - np.asarray(targets[c])) for c in COLOURS) < min_robot_distance:
                continue
            scenes.append(
                {
                    "robot": (float(robot[0]), float(robot[1]), float(info["heading"])),
                    "targets": {c: (float(targets[c][0]), float(targets[c][1])) for c in COLOURS},
                }
            )
    finally:
        env.close()
    return scenes


def first_target_reached(
    positions: np.ndarray, targets: np.ndarray, radius: float | None = None
) -> tuple[str, int]:
    """
    The first target the robot ends a step within ``radius`` (default: the env's target radius) of
    (any colour, in or out of sequence), and the step count at which it did; ``("none", -1)`` if it
    never did.

    :param positions: (T + 1, 2) positions p_0 .. p_T (p_0, the start, is not checked).
    :param targets: (3, 2) target positions in R, G, B order.
    """
    if radius is None:
        radius = env_geometry()["target_radius"]
    d = np.linalg.norm(positions[1:, None, :] - np.asarray(targets)[None, :, :], axis=2)  # (T, 3)
    inside = d < radius
    hits = np.flatnonzero(inside.any(axis=1))
    if len(hits) == 0:
        return "none", -1
    t = int(hits[0])
    return COLOURS[int(np.argmin(d[t]))], t + 1


def dwell_target(positions: np.ndarray, targets: np.ndarray, distance: float = 1.0) -> str:
    """
    The target near which (closer than ``distance``) the robot spent the most steps p_1 .. p_T,
    ``"none"`` if it was never that close to any: the target an agent circles around when it keeps
    pursuing one sub-goal, robust to passing through another target on the way.
    """
    d = np.linalg.norm(positions[1:, None, :] - np.asarray(targets)[None, :, :], axis=2)
    counts = (d < distance).sum(axis=0)
    return "none" if counts.max() == 0 else COLOURS[int(np.argmax(counts))]


def run_clamp_experiment(
    model: Any,
    clamp_c: np.ndarray,
    clamp_u: np.ndarray,
    level: int,
    scenes: Sequence[Mapping[str, Any]],
    env_kwargs: Mapping[str, Any] | None = None,
    seed: int = 0,
    deterministic: bool = False,
    max_steps: int | None = None,
    include_unclamped: bool = True,
    radius: float | None = None,
    dwell_distance: float | None = None,
) -> tuple[list[dict[str, Any]], list[EpisodeRecording]]:
    """
    Run the agent from every scene with ``level`` held at each row of (clamp_c, clamp_u), and
    (optionally) unclamped.

    :param radius: Distance that counts as reaching a target (default: the env's ``target_radius``).
    :param dwell_distance: Distance of :func:`dwell_target` (default 2.5 radii, 1.0).
    :return: One summary row per condition (``condition``, ``clamp_target``, ``n_episodes``,
        ``fraction_first_is_target`` and the fraction for each first target touched, and the same
        for the :func:`dwell_target`) and the recordings.
    """
    env_kwargs = dict(env_kwargs or {})
    sequence = env_kwargs.get("sequence", "RGB")
    if radius is None:
        radius = env_geometry(env_kwargs)["target_radius"]
    if dwell_distance is None:
        dwell_distance = 2.5 * radius
    conditions: list[tuple[str, str, dict[int, tuple[np.ndarray, np.ndarray]] | None]] = []
    if include_unclamped:
        conditions.append(("not clamped", sequence[0], None))
    for k in range(len(clamp_c)):
        target = sequence[k]
        conditions.append((f"clamp {k + 1}: sub-goal {target}", target, {level: (clamp_c[k], clamp_u[k])}))
    rows, recordings = [], []
    for name, target, clamp in conditions:
        rec = record_episodes(
            model,
            env_kwargs,
            len(scenes),
            seed=seed,
            deterministic=deterministic,
            reset_options=list(scenes),
            clamp=clamp,
            max_steps=max_steps,
            meta={"condition": name, "clamp_target": target},
        )
        firsts = [
            first_target_reached(rec.positions[rec.position_steps(e)], rec.targets[e], radius)
            for e in range(rec.n_episodes)
        ]
        letters = [f for f, _ in firsts]
        dwells = [
            dwell_target(rec.positions[rec.position_steps(e)], rec.targets[e], dwell_distance)
            for e in range(rec.n_episodes)
        ]
        steps = [t for f, t in firsts if t > 0]
        row: dict[str, Any] = {
            "condition": name,
            "clamped_level": "none" if clamp is None else rec.level_name(level),
            "clamp_target": target,
            "n_episodes": rec.n_episodes,
            "fraction_first_is_target": float(np.mean([f == target for f in letters])),
        }
        for colour in (*COLOURS, "none"):
            row[f"fraction_first_{colour}"] = float(np.mean([f == colour for f in letters]))
        row["mean_steps_to_first"] = float(np.mean(steps)) if steps else math.nan
        row["fraction_dwell_is_target"] = float(np.mean([f == target for f in dwells]))
        for colour in (*COLOURS, "none"):
            row[f"fraction_dwell_{colour}"] = float(np.mean([f == colour for f in dwells]))
        rows.append(row)
        recordings.append(rec)
    return rows, recordings
