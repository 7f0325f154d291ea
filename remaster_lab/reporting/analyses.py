"""
The analyses the results page runs on the runs' phase-end models: the consistency of sub-goal
representation of every finished phase (the paper's Table 1) and the clamping of one ReMASTER
agent (the paper's Figure 5), through :mod:`remaster_lab.analysis`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch as th

from remaster_lab.analysis.commands import clamp
from remaster_lab.analysis.consistency import recording_consistency
from remaster_lab.analysis.recording import record_episodes
from remaster_lab.experiments.run_dir import RunDir
from remaster_lab.reporting.metrics import REPORTED_VARIANTS, TABLE1_VARIANTS
from remaster_lab.reporting.runs import RunData, run_env_kwargs
from sb3_remaster import ReMASTER


def consistency_rows(runs: Sequence[RunData], episodes: int, seed: int) -> list[dict[str, Any]]:
    """Consistency of every level of every finished phase's model of Table 1's variants, from
    ``episodes`` recorded evaluation episodes (scenes and noise seeded by ``seed``)."""
    rows = []
    for run in sorted(runs, key=lambda run: (REPORTED_VARIANTS.index(run.variant), run.seed)):  # Table 1's order
        if run.variant not in TABLE1_VARIANTS:
            continue
        for phase in sorted(run.success):
            model_path = RunDir(run.run_dir).phase_model(phase)
            if not run.complete(phase) or not model_path.exists():
                continue
            sequence = run.protocol.phase(phase).sequence
            model = ReMASTER.load(model_path, device="cpu")
            recording = record_episodes(
                model,
                {**run_env_kwargs(run), "sequence": sequence},
                episodes,
                seed=seed,
                meta={"phase": sequence, "agent": f"{run.variant}/seed_{run.seed}"},
            )
            result = recording_consistency(recording, "successful")
            for level, value in result["levels"].items():
                rows.append(
                    {
                        "variant": recording.meta["variant"],
                        "run": f"{run.variant}/seed_{run.seed}",
                        "phase": sequence,
                        "level": level,
                        "consistency": value,
                        "n_episodes": result["n_episodes"],
                        "selection": result["selection"],
                    }
                )
            print(f"consistency {run.variant}/seed_{run.seed} phase {phase}: {result['levels']}", flush=True)
    return rows


def clamp_agent(runs: Sequence[RunData]) -> tuple[RunData, int] | None:
    """The paper clamps "an agent after finishing the consecutive relearning task": the ReMASTER
    run with the lowest seed that finished phase 3 (else phase 1, for a phase-1-only collection)."""
    for phase in (3, 1):
        candidates = [
            run
            for run in runs
            if run.variant == "remaster" and run.complete(phase) and RunDir(run.run_dir).phase_model(phase).exists()
        ]
        if candidates:
            return min(candidates, key=lambda run: run.seed), phase
    return None


@dataclass(frozen=True)


class ClampReport:
    """The clamping of the page: the agent, its phase and the folder of each clamped level."""

    run: RunData
    phase: int
    folders: Mapping[str, Path]


def run_clamps(run: RunData, phase: int, out: Path, record_episodes_n: int, scenes: int) -> ClampReport:
    """Clamp the high and the low level of the run's model at the end of ``phase`` (the analysis'
    ``clamp``), into ``out/clamp_high`` and ``out/clamp_low``, without the clamped episodes."""
    th.set_num_threads(1)  # as the analysis' command line
    model = RunDir(run.run_dir).phase_model(phase)
    sequence = run.protocol.phase(phase).sequence
    written = {}
    for level in ("high", "low"):
        folder = out / f"clamp_{level}"
        result = clamp(
            str(model),
            level=level,
            env_kwargs={**run_env_kwargs(run), "sequence": sequence},
            record_episodes=record_episodes_n,
            select="successful",
            episodes=scenes,
            out_dir=str(folder),
            say=lambda text: print(text, flush=True),
        )
        result.report(lambda text: print(text, flush=True))
        # The clamped episodes themselves (several MB) are not kept: the figure and summary are.
        for recording in folder.glob("clamp_episodes_*.npz"):
            recording.unlink()
        written[level] = folder
    return ClampReport(run, phase, written)
