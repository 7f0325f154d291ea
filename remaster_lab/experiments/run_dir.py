"""
The run directory ``OUT/<variant>/seed_<S>/`` of one run, as one object (``RunDir``): every path in
it, its identity (``config.json``) and its status, the episode log, and the atomic writes.

- ``config.json``: the variant, seed, protocol, overrides and the resolved arguments; a restart
  with different ones is refused.
- ``episodes.csv``: one row per finished episode (``CSV_COLUMNS``).
- ``tb/``: TensorBoard logs (SB3's ``rollout/``, ``train/`` and ``protocol/phase``), x = env steps.
- ``model_phase<k>.zip`` (``RunDir.phase_model(k)``): the model (with optimiser state) at the end
  of phase k; ``model_final.zip`` (``RunDir.final_model``) the last one.
- ``checkpoint/``: the latest checkpoint (``checkpoint.Checkpoints``), removed when the run finishes.
  With a checkpoint root (``RunDir.checkpoint_root``, ``--checkpoint-root``, or the environment
  variable ``SB3_REMASTER_CHECKPOINT_ROOT``) it is ``<root>/<run path>/checkpoint/`` instead, on
  scratch storage outside the checkout, while everything else stays here: a fresh clone given the
  same root resumes the run from it.
- ``progress.json``: phase and episode counts, for the sweep's progress display.
- ``error.txt``: the traceback of a run that failed (removed when it is started again).
- ``episodes.csv.abandoned-<time>``: the whole episode log as it was before a restart from an
  earlier point cut rows from it (``EpisodeLog``); logged episodes are never dropped.
- ``done.json``: written last; a run that has it is skipped, unless it is rerun with more phases
  (the same protocol with phases added at the end), when it continues into them.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import re
import shutil
import time
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm

try:
    import fcntl
except ImportError:  # pragma: no cover  (Windows: no run-directory lock)
    fcntl = None  # type: ignore[assignment]

CONFIG_FILE = "config.json"
CSV_FILE = "episodes.csv"
DONE_FILE = "done.json"
PROGRESS_FILE = "progress.json"
ERROR_FILE = "error.txt"
CHECKPOINT_DIR = "checkpoint"
TB_DIR = "tb"
LOCK_FILE = ".lock"
FINAL_MODEL = "model_final.zip"
#: The environment variable with the default checkpoint root (``RunDir.checkpoint_root``).
CHECKPOINT_ROOT_ENV = "SB3_REMASTER_CHECKPOINT_ROOT"
ABANDONED_PREFIX = f"{CSV_FILE}.abandoned-"


class AbandonedAttempt(NamedTuple):
    """An abandoned attempt's log (``episodes.csv.abandoned-<time>``) against the run's ``episodes.csv``."""

    logged: int  # episodes its log holds
    cut: int  # the last of them that the restart cut: those after the rows it shares with episodes.csv
    rerun_identically: int  # of the cut ones, how many episodes.csv logged again with the same values
    # (all but the wall time), in order from the first: all of them where the rerun was deterministic
    not_rerun_yet: int  # of the cut ones, how many lie beyond the end of episodes.csv (0 once it is past them)

    @property
    def deterministic_so_far(self) -> bool:
        """Whether every cut episode that episodes.csv has logged again is the same (and there was one)."""
        return 0 < self.rerun_identically == self.cut - self.not_rerun_yet
#: File name of the model at the end of phase k (``RunDir.phase_model``).
PHASE_MODEL_PATTERN = "model_phase{}.zip"
#: Episodes between two TensorBoard dumps of a run; a dump holds the last update's ``train/`` statistics.
LOG_INTERVAL_EPISODES = 10
_PHASE_MODEL_RE = re.compile(r"^model_phase(\d+)\.zip$")

#: Columns of ``episodes.csv``, one row per finished episode.
CSV_COLUMNS = (
    "phase",  # protocol phase, 1-based
    "sequence",  # its target order
    "phase_episode",  # episode index within the phase, 0-based
    "episode",  # episode index within the run, 0-based
    "timesteps",  # env steps of the run so far, this episode included
    "steps",  # length of the episode
    "return",  # undiscounted return
    "success",  # 1 if the sequence was completed within 50 steps (info["is_success"])
    "action_noise",  # OU amplitude e of the episode
    "neuronal_noise_low",  # neuronal noise std of level 1 in the episode (schedule included)
    "neuronal_noise_high",  # same for the top level (= low for one-level cores; 0 for the LSTM)
    "wall_time",  # Unix time at the end of the episode
)

#: Compared between a run directory's ``config.json`` and a restart.
COMPARED_CONFIG_KEYS = (
    "variant",
    "seed",
    "protocol",
    "model_kwargs",
    "policy_kwargs",
    "env_kwargs",
    "model_class",
)
#: The model class of a config written before ``config.json`` recorded one.
DEFAULT_MODEL_CLASS = "sb3_remaster.remaster.remaster.ReMASTER"
_CONFIG_DEFAULTS = {"model_class": DEFAULT_MODEL_CLASS}
#: ReMASTER's default replay when a config was written (its ``replay_defaults``): the port's until
#: 2026-12-22 (configs without the key), the authors' since. A run's identity holds its replay in
#: full (``config_value``), so a run of the old defaults is never resumed or extended with the new.
REPLAY_DEFAULTS: dict[str, dict[str, Any]] = {
    "port": {"replay_buffer_kwargs": {"pad_episodes": False, "unsampled_newest": 0}, "pass_b_from_stored_state": False},
    "authors": {
        "replay_buffer_kwargs": {"pad_episodes": None, "unsampled_newest": None},
        "pass_b_from_stored_state": True,
    },
}
CURRENT_REPLAY_DEFAULTS = "authors"


# ----- files -----------------------------------------------------------------------------------------
def write_json_atomic(path: Path, data: Mapping[str, Any]) -> None:
    """Write JSON to a temporary file, then rename it over ``path`` (readers never see half a file)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as file:
        json.dump(data, file, indent=1, default=repr)
        file.write("\n")
    os.replace(tmp, path)


def read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def read_episode_log(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """``episodes.csv`` as one array per column (``sequence`` as strings, the rest as floats)."""
    with open(path, newline="") as file:
        # A run that is being written may end in half a row: leave incomplete rows out
        rows = [row for row in csv.DictReader(file) if row.get(CSV_COLUMNS[-1])]
    columns: dict[str, np.ndarray] = {}
    for column in CSV_COLUMNS:
        values = [row.get(column) or "nan" for row in rows]
        columns[column] = np.asarray(values, dtype=str if column == "sequence" else np.float64)
    return columns


def count_rows(path: Path) -> int:
    """Complete rows (ending in a newline) of a CSV file after its header; 0 if there is none."""
    if not path.exists():
        return 0
    return sum(1 for line in path.read_text().splitlines(keepends=True)[1:] if line.endswith("\n"))


def unique_abandoned_path(root: Path) -> Path:
    """A new ``episodes.csv.abandoned-<unix time>`` in ``root`` (``-<time>-<k>`` if that one exists)."""
    stamp = int(time.time())
    path, k = root / f"{ABANDONED_PREFIX}{stamp}", 1
    while path.exists():
        path, k = root / f"{ABANDONED_PREFIX}{stamp}-{k}", k + 1
    return path


class EpisodeLog:
    """
    Appends rows to ``episodes.csv``; opening it keeps the first ``keep_rows`` rows only. Before it
    cuts complete rows (a restart from an earlier point), the whole file is copied to
    ``episodes.csv.abandoned-<time>``: logged episodes are never lost.
    """

    def __init__(self, path: Path, keep_rows: int) -> None:
        self.path = path
        lines = path.read_text().splitlines(keepends=True) if path.exists() else []
        header = ",".join(CSV_COLUMNS) + "\n"
        if lines and lines[0] != header:
            raise ValueError(f"{path} does not have the columns of this version ({', '.join(CSV_COLUMNS)})")
        complete = [line for line in lines[1:] if line.endswith("\n")]
        if len(complete) < keep_rows:
            raise ValueError(f"{path} has {len(complete)} rows but the checkpoint expects {keep_rows}")
        #: The copy made of the log before rows were cut, if any
        self.abandoned: Path | None = None
        if len(complete) > keep_rows:
            self.abandoned = unique_abandoned_path(path.parent)
            shutil.copyfile(path, self.abandoned)
            warnings.warn(
                f"{path}: restarting from episode {keep_rows} cuts {len(complete) - keep_rows} logged episodes; "
                f"the log as it was is kept in {self.abandoned.name}",
                stacklevel=3,
            )
        if len(lines) != keep_rows + 1:  # rows after the checkpoint (or none yet): rewrite
            tmp = path.with_name(f".{path.name}.tmp")
            tmp.write_text(header + "".join(complete[:keep_rows]))
            os.replace(tmp, path)
        self.rows = keep_rows
        self._file = open(path, "a", newline="")
        # "\n" as the header and the kept rows have (csv's default "\r\n" gave a log of mixed line ends)
        self._writer = csv.writer(self._file, lineterminator="\n")

    def append(self, row: Mapping[str, Any]) -> None:
        self._writer.writerow([row[column] for column in CSV_COLUMNS])
        self._file.flush()
        self.rows += 1

    def sync(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()


# ----- configs ---------------------------------------------------------------------------------------
def plain(data: Any) -> Any:
    """JSON-compatible copy (tuples become lists), for configs and their comparison."""
    return json.loads(json.dumps(data, default=repr))


def config_value(config: Mapping[str, Any], key: str) -> Any:
    """
    ``config[key]`` as compared between runs (plain JSON; the default for keys older configs lack).
    ``model_kwargs`` comes with the replay in full: the given replay arguments over the defaults of
    the config's time (``REPLAY_DEFAULTS``).
    """
    value = plain(config.get(key, _CONFIG_DEFAULTS.get(key)))
    if key == "model_kwargs":
        defaults = REPLAY_DEFAULTS[config.get("replay_defaults", "port")]
        given = value or {}
        value = {
            **defaults,
            **given,
            "replay_buffer_kwargs": {**defaults["replay_buffer_kwargs"], **given.get("replay_buffer_kwargs", {})},
        }
    return value


def config_phases(config: Mapping[str, Any] | None) -> list[Any]:
    """The phases of a config's (or a ``done.json``'s) protocol, as plain dicts."""
    return plain((config or {}).get("protocol") or {}).get("phases", [])


def config_differences(stored: Mapping[str, Any], config: Mapping[str, Any]) -> list[str]:
    """The compared settings (``COMPARED_CONFIG_KEYS``) in which ``config`` differs from ``stored``,
    each as ``"key: stored <value>, now <value>"``."""
    return [
        f"{key}: stored {config_value(stored, key)!r}, now {config_value(config, key)!r}"
        for key in COMPARED_CONFIG_KEYS
        if config_value(stored, key) != config_value(config, key)
    ]


def extends_protocol(stored: Mapping[str, Any], config: Mapping[str, Any]) -> bool:
    """Whether ``config`` only adds phases after the stored run's, all else equal."""
    others = [key for key in COMPARED_CONFIG_KEYS if key != "protocol"]
    if any(config_value(stored, key) != config_value(config, key) for key in others):
        return False
    stored_phases, new_phases = config_phases(stored), config_phases(config)
    return len(stored_phases) < len(new_phases) and new_phases[: len(stored_phases)] == stored_phases


# ----- the run directory -----------------------------------------------------------------------------
class RunLockedError(RuntimeError):
    """Another process holds the run directory's lock (it is running that run)."""


@dataclass(frozen=True)
class RunDir:
    """
    One run's directory and every path in it. Only this class spells the file names: use its
    properties and ``phase_model(k)`` instead of joining names to the path.

    :param root: The directory, ``OUT/<variant>/seed_<S>`` for the runner (``RunDir.of``).
    :param checkpoint_root: Where the heavy checkpoint goes: ``<checkpoint_root>/<run path>/checkpoint``
        (``run_path``), outside the run directory; ``None``: ``root/checkpoint``.
    """

    root: Path
    checkpoint_root: Path | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))
        if self.checkpoint_root is not None:
            object.__setattr__(self, "checkpoint_root", Path(self.checkpoint_root).expanduser())

    @classmethod
    def of(
        cls,
        out: str | os.PathLike[str],
        variant: str,
        seed: int,
        checkpoint_root: str | os.PathLike[str] | None = None,
    ) -> RunDir:
        """The directory ``run_experiment`` writes variant ``variant``'s seed ``seed`` to under ``out``."""
        root = None if checkpoint_root is None else Path(checkpoint_root)
        return cls(Path(out) / variant / f"seed_{int(seed)}", root)

    @property
    def run_path(self) -> Path:
        """
        The run's path under a checkpoint root: the run directory relative to the working directory
        (a clone's root, so that another clone finds the same checkpoint), or, for a directory
        outside it, its absolute path without the leading ``/``.
        """
        absolute = self.root.resolve()
        try:
            return absolute.relative_to(Path.cwd().resolve())
        except ValueError:
            return absolute.relative_to(absolute.anchor)

    def __fspath__(self) -> str:
        return os.fspath(self.root)

    def __str__(self) -> str:
        return str(self.root)

    # -- paths --
    @property
    def config_path(self) -> Path:
        return self.root / CONFIG_FILE

    @property
    def episodes_path(self) -> Path:
        return self.root / CSV_FILE

    @property
    def done_path(self) -> Path:
        return self.root / DONE_FILE

    @property
    def progress_path(self) -> Path:
        return self.root / PROGRESS_FILE

    @property
    def error_path(self) -> Path:
        return self.root / ERROR_FILE

    @property
    def tb_dir(self) -> Path:
        return self.root / TB_DIR

    @property
    def checkpoint_dir(self) -> Path:
        if self.checkpoint_root is None:
            return self.root / CHECKPOINT_DIR
        return self.checkpoint_root / self.run_path / CHECKPOINT_DIR

    @property
    def lock_path(self) -> Path:
        return self.root / LOCK_FILE

    @property
    def final_model(self) -> Path:
        """The model at the end of the run (a copy of the last phase's)."""
        return self.root / FINAL_MODEL

    def phase_model(self, phase: int) -> Path:
        """The model (with optimiser state) at the end of phase ``phase`` (its 1-based protocol index)."""
        return self.root / PHASE_MODEL_PATTERN.format(int(phase))

    def phase_models(self) -> dict[int, Path]:
        """The phase models there are, by phase index, in order."""
        found = {}
        if self.root.is_dir():
            for entry in self.root.iterdir():
                match = _PHASE_MODEL_RE.match(entry.name)
                if match:
                    found[int(match.group(1))] = entry
        return dict(sorted(found.items()))

    def abandoned_attempts(self) -> list[AbandonedAttempt]:
        """Every abandoned attempt, oldest first, against today's ``episodes.csv``."""
        def complete_rows(path: Path) -> list[str]:
            return [line for line in path.read_text().splitlines(keepends=True)[1:] if line.endswith("\n")]

        def values(row: str) -> list[str]:  # a row without its wall time (the last column), which no rerun repeats
            return row.rstrip("\n").split(",")[:-1]

        kept = complete_rows(self.episodes_path) if self.episodes_path.exists() else []
        attempts = []
        for path in self.abandoned_logs():
            rows = complete_rows(path)
            shared = next((i for i, (a, b) in enumerate(zip(rows, kept)) if a != b), min(len(rows), len(kept)))
            cut = list(zip(rows[shared:], kept[shared:]))
            rerun = next((i for i, (a, b) in enumerate(cut) if values(a) != values(b)), len(cut))
            attempts.append(AbandonedAttempt(len(rows), len(rows) - shared, rerun, max(len(rows) - len(kept), 0)))
        return attempts

    def abandoned_logs(self) -> list[Path]:
        """The episode logs of the attempts abandoned so far, oldest first."""
        if not self.root.is_dir():
            return []
        found = [entry for entry in self.root.iterdir() if entry.name.startswith(ABANDONED_PREFIX)]

        def stamp(entry: Path) -> tuple[int, ...]:  # <time> or <time>-<k>
            return tuple(int(part) for part in entry.name[len(ABANDONED_PREFIX) :].split("-") if part.isdigit())

        return sorted(found, key=stamp)

    # -- reading --
    def exists(self) -> bool:
        return self.config_path.exists()

    def read_config(self) -> dict[str, Any] | None:
        return read_json(self.config_path)

    def read_done(self) -> dict[str, Any] | None:
        return read_json(self.done_path)

    def read_progress(self) -> dict[str, Any] | None:
        return read_json(self.progress_path)

    def read_episodes(self) -> dict[str, np.ndarray] | None:
        """``episodes.csv`` by column (``read_episode_log``), ``None`` without one."""
        return read_episode_log(self.episodes_path) if self.episodes_path.exists() else None

    @property
    def is_done(self) -> bool:
        return self.done_path.exists()

    def status(self, config: Mapping[str, Any]) -> str:
        """
        ``"new"``, ``"resume"``, ``"done"`` or ``"extend"`` for the config of a (re)start.
        ``"extend"``: the directory holds the same run with fewer phases (say phase 1 of the
        protocol), which continues into the added ones (also when such an extension was cut short).

        :raises ValueError: if the directory holds a run with another config.
        """
        if not self.config_path.exists():
            return "new"
        stored = json.loads(self.config_path.read_text())
        if extends_protocol(stored, config):
            return "extend"
        differences = config_differences(stored, config)
        if differences:
            details = "; ".join(differences)
            raise ValueError(
                f"{self.root} holds a run with other settings ({details}). Use another --out, or delete the "
                "directory to start over."
            )
        done = self.read_done()
        if done is None:
            return "resume"
        # done.json of the shorter protocol of an extension that was killed before removing it
        if "protocol" in done and extends_protocol({**stored, "protocol": done["protocol"]}, config):
            return "extend"
        return "done"

    # -- writing --
    def create(self) -> None:
        self.root.mkdir(parents=True, exist_ok=True)

    def write_config(self, config: Mapping[str, Any]) -> None:
        write_json_atomic(self.config_path, config)

    def write_done(self, done: Mapping[str, Any]) -> None:
        write_json_atomic(self.done_path, done)

    def remove_done(self) -> None:
        self.done_path.unlink(missing_ok=True)

    def write_progress(self, progress: Mapping[str, Any]) -> None:
        write_json_atomic(self.progress_path, progress)

    def write_error(self, text: str) -> None:
        self.error_path.write_text(text)

    def clear_error(self) -> None:
        self.error_path.unlink(missing_ok=True)

    def open_episode_log(self, keep_rows: int) -> EpisodeLog:
        return EpisodeLog(self.episodes_path, keep_rows)

    def save_model(self, model: BaseAlgorithm, path: Path) -> None:
        """``model.save(path)`` through a temporary folder and a rename (never half a file at ``path``)."""
        tmp = path.with_name(f".{path.name}.tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        model.save(tmp / path.name)
        os.replace(tmp / path.name, path)
        shutil.rmtree(tmp, ignore_errors=True)

    def publish_final_model(self, last_phase: int) -> None:
        """Copy the last phase's model to ``model_final.zip`` (atomically)."""
        tmp = self.final_model.with_name(f".{self.final_model.name}.tmp")
        shutil.copyfile(self.phase_model(last_phase), tmp)
        os.replace(tmp, self.final_model)

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the directory's lock (another process running the same run is refused)."""
        if fcntl is None:  # pragma: no cover
            yield
            return
        with open(self.lock_path, "w") as handle:
            try:
                fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise RunLockedError(f"another process is running {self.root}") from None
            try:
                yield
            finally:
                fcntl.flock(handle.fileno(), fcntl.LOCK_UN)
