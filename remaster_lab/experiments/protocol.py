"""
The consecutive relearning protocol (paper Section 3.2; the authors' code, its relearning loop): one
agent learns a sequence of phases, each a target order of the sequential target-reaching task with its own
episode budget and its own noise-decay rate.

At the start of every phase the runner (``runner.py``) changes the env's sequence, empties the replay
buffer and restarts both noise schedules and the warm-up; weights and optimiser state carry over.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sb3_remaster.envs.sequential_targets import check_sequence  # the env's validation of a target order

#: The paper's phases: RGB for 12,000 episodes, then GBR and BGR for 3,000 each.
PAPER_SEQUENCES: tuple[str, ...] = ("RGB", "GBR", "BGR")
PAPER_EPISODES: tuple[int, ...] = (12_000, 3_000, 3_000)
#: Both noise schedules decay as exp(-episode / T): T = 3000 in phase 1, 750 when relearning.
PAPER_DECAY_EPISODES: tuple[float, ...] = (3000.0, 750.0, 750.0)
#: Decay time constant of phases past the third when none is given (the relearning rate).
RELEARNING_DECAY_EPISODES = 750.0


@dataclass(frozen=True)
class Phase:
    """
    One phase of the protocol.

    :param index: Position in the protocol, 1-based (the paper's "phase 1, 2, 3").
    :param sequence: Target order of the phase, e.g. ``"GBR"`` (the env's ``sequence=``).
    :param episodes: Episode budget of the phase.
    :param decay_episodes: Time constant T of both noise schedules in this phase: the action noise
        amplitude is ``0.75 exp(-episode / T) + 0.1`` and the neuronal noise std ``sigma_0 exp(-episode
        / T)``, the episode counted from the phase start. ``math.inf`` means no decay.
    """

    index: int
    sequence: str
    episodes: int
    decay_episodes: float

    @property
    def decay_rate(self) -> float:
        """Per-episode decay ``1 / decay_episodes`` (ReMASTER's ``action_noise_decay``)."""
        return 0.0 if math.isinf(self.decay_episodes) else 1.0 / self.decay_episodes

    @property
    def title(self) -> str:
        return f"Phase {self.index}: {self.sequence}"

    def to_dict(self) -> dict[str, Any]:
        decay: float | str = "inf" if math.isinf(self.decay_episodes) else self.decay_episodes
        return {
            "index": self.index,
            "sequence": self.sequence,
            "episodes": self.episodes,
            "decay_episodes": decay,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Phase:
        return cls(
            int(data["index"]), str(data["sequence"]), int(data["episodes"]), float(data["decay_episodes"])
        )


@dataclass(frozen=True)
class Protocol:
    """An ordered tuple of phases (see ``make_protocol``)."""

    phases: tuple[Phase, ...]

    def __iter__(self):
        return iter(self.phases)

    def __len__(self) -> int:
        return len(self.phases)

    def phase(self, index: int) -> Phase:
        """The phase with 1-based ``index``."""
        for phase in self.phases:
            if phase.index == index:
                return phase
        raise KeyError(f"the protocol has no phase {index} (it has {len(self.phases)})")

    def to_dict(self) -> dict[str, Any]:
        return {"phases": [phase.to_dict() for phase in self.phases]}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Protocol:
        return cls(tuple(Phase.from_dict(phase) for phase in data["phases"]))


def make_protocol(
    episodes: Sequence[int] | None = None,
    sequences: Sequence[str] | None = None,
    decay_episodes: Sequence[float] | None = None,
) -> Protocol:
    """
    Build a protocol; everything left out is the paper's.

    :param episodes: Episode budget of each phase (paper: 12000, 3000, 3000).
    :param sequences: Target order of each phase (paper: RGB, GBR, BGR).
    :param decay_episodes: Noise-decay time constant of each phase (paper: 3000, 750, 750). It does
        **not** scale with the budgets: with short budgets, give shorter ones too.
    :return: The protocol.
    """
    n_phases = next(
        (len(x) for x in (episodes, sequences, decay_episodes) if x is not None), len(PAPER_SEQUENCES)
    )
    if n_phases < 1:
        raise ValueError("a protocol needs at least one phase")
    if episodes is None:
        if n_phases > len(PAPER_EPISODES):
            raise ValueError(f"give the episode budget of each of the {n_phases} phases")
        episodes = PAPER_EPISODES[:n_phases]
    if sequences is None:
        if n_phases > len(PAPER_SEQUENCES):
            raise ValueError(f"give the sequence of each of the {n_phases} phases")
        sequences = PAPER_SEQUENCES[:n_phases]
    if decay_episodes is None:
        decay_episodes = tuple(
            PAPER_DECAY_EPISODES[i] if i < len(PAPER_DECAY_EPISODES) else RELEARNING_DECAY_EPISODES
            for i in range(n_phases)
        )
    lengths = {"episodes": len(episodes), "sequences": len(sequences), "decay_episodes": len(decay_episodes)}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"episodes, sequences and decay_episodes need one entry per phase, got {lengths}")
    phases = []
    for index, (budget, sequence, decay) in enumerate(zip(episodes, sequences, decay_episodes), start=1):
        if isinstance(budget, bool) or not isinstance(budget, (int, np.integer)) or budget < 1:
            raise ValueError(f"episode budgets must be integers >= 1, got {budget!r} for phase {index}")
        decay = float(decay)
        if not decay > 0:
            raise ValueError(f"decay_episodes must be > 0 (inf: no decay), got {decay!r} for phase {index}")
        sequence = check_sequence(sequence, f"the sequence of phase {index}")
        phases.append(Phase(index, sequence, int(budget), decay))
    return Protocol(tuple(phases))


#: The paper's protocol.
PAPER_PROTOCOL = make_protocol()


def derive_seed(seed: int, *keys: int) -> int:
    """A 31-bit seed derived from ``seed`` and ``keys`` (independent streams for phases and resumes)."""
    return int(np.random.SeedSequence([int(seed), *(int(k) for k in keys)]).generate_state(1)[0] >> 1)


def parse_int_list(text: str) -> list[int]:
    """``"12000,3000,3000"`` -> ``[12000, 3000, 3000]``."""
    try:
        return [int(part) for part in _split(text)]
    except ValueError:
        raise ValueError(f"expected comma-separated integers, got {text!r}") from None


def parse_float_list(text: str) -> list[float]:
    """``"3000,750,750"`` -> floats (``inf`` allowed)."""
    try:
        return [float(part) for part in _split(text)]
    except ValueError:
        raise ValueError(f"expected comma-separated numbers, got {text!r}") from None


def parse_seeds(text: str) -> list[int]:
    """``"0-19"``, ``"0,3,5"`` or ``"0-4,10-12"`` -> the seeds, in order, without repeats."""
    seeds: list[int] = []
    for part in _split(text):
        match = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if match is None or (match.group(2) is not None and int(match.group(2)) < int(match.group(1))):
            raise ValueError(f"seeds are integers >= 0 or ranges like 0-19, comma-separated; got {text!r}")
        low = int(match.group(1))
        high = low if match.group(2) is None else int(match.group(2))
        seeds.extend(range(low, high + 1))
    return list(dict.fromkeys(seeds))


def parse_names(text: str) -> list[str]:
    """``"a,b, c"`` -> ``["a", "b", "c"]``."""
    return _split(text)


def _split(text: str | Iterable[str]) -> list[str]:
    if not isinstance(text, str):
        text = ",".join(text)
    parts = [part.strip() for part in text.split(",")]
    if not parts or any(part == "" for part in parts):
        raise ValueError(f"expected a comma-separated list without empty entries, got {text!r}")
    return parts
