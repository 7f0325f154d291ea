"""
Checkpoints of a run: what the runner knows at a checkpoint (``CheckpointState``, in ``state.json``)
and the store that writes and finds them (``Checkpoints``).

A checkpoint folder ``ckpt-N/`` holds

- ``model.zip``: the model with its optimiser state (``model.save``);
- ``replay_buffer.pkl``: the replay buffer (mid-phase checkpoints only: a phase starts empty);
- ``collection.pkl``: the model's collection state (``ReMASTER.get_collection_state``): the env
  with its episode in progress, the last observation, the recurrent and OU noise states and every
  random generator the run draws from; with it a resume continues the run exactly as if it had
  not stopped. Checkpoints written before it existed, and those the runner makes from a phase
  model (``collection=False``), resume as before: from the checkpoint's step with new seeds.
- ``run.json``: the identity of the run it belongs to (``run_dir.COMPARED_CONFIG_KEYS`` of its
  config); a run with another identity refuses it (``Checkpoints.check_identity``).
- ``episodes.csv``: the run's episode log up to the checkpoint, so that a checkpoint kept outside the
  run directory (a checkpoint root) resumes in a fresh clone whose log is older than it.

``state.json`` names the folder and holds the ``CheckpointState``.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import shutil
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from remaster_lab.experiments.run_dir import (
    COMPARED_CONFIG_KEYS,
    config_differences,
    config_value,
    count_rows,
    extends_protocol,
    read_json,
    write_json_atomic,
)

STATE_FILE = "state.json"
IDENTITY_FILE = "run.json"
EPISODES_FILE = "episodes.csv"
MODEL_FILE = "model.zip"
BUFFER_FILE = "replay_buffer.pkl"
COLLECTION_FILE = "collection.pkl"
#: Version of ``collection.pkl``'s layout.
COLLECTION_FORMAT = 1


@dataclass(frozen=True)
class CheckpointState:
    """
    Where a run stands at a checkpoint (``state.json``).

    :param phase: Index of the protocol phase the run is in (or starts next).
    :param phase_started: Whether that phase has begun (its env made, its buffer emptied), i.e. the
        checkpoint is inside it; ``False`` at a boundary between two phases.
    :param phase_episodes: Episodes of the phase logged so far.
    :param csv_rows: Rows of ``episodes.csv`` at the checkpoint (the rows after it are dropped).
    :param num_timesteps: Env steps of the run (the model's ``num_timesteps``).
    :param recent_success: Success of the phase's last (up to 100) episodes, for ``progress.json``.
    :param buffer: Whether ``replay_buffer.pkl`` is there.
    :param collection: Whether ``collection.pkl`` is there (an exact resume).
    :param dir: The checkpoint's folder, set by ``Checkpoints.save``.
    :param counter: Checkpoints of the run so far, this one included (names the folder).
    :param saved_at: Unix time of the save.
    :param save_seconds: How long the save took.
    """

    phase: int
    phase_started: bool
    phase_episodes: int
    csv_rows: int
    num_timesteps: int
    recent_success: tuple[bool, ...] = ()
    buffer: bool = False
    collection: bool = False
    dir: str = ""
    counter: int = 0
    saved_at: float = 0.0
    save_seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["recent_success"] = [int(success) for success in self.recent_success]
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CheckpointState:
        """From ``state.json``, also of older versions (the fields they lack take their defaults)."""
        names = {field.name for field in dataclasses.fields(cls)}
        values = {key: value for key, value in data.items() if key in names}
        values["recent_success"] = tuple(bool(s) for s in values.get("recent_success", ()))
        for key in ("phase", "phase_episodes", "csv_rows", "num_timesteps", "counter"):
            if key in values:
                values[key] = int(values[key])
        for key in ("phase_started", "buffer", "collection"):
            if key in values:
                values[key] = bool(values[key])
        return cls(**values)


class Checkpoints:
    """
    Checkpoints in ``root``: each is written into its own ``ckpt-N`` folder, then ``state.json``
    (renamed into place) points to it, then older folders are removed; a kill at any moment leaves
    the previous checkpoint or the new one, never a mix.
    """

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def latest(self) -> CheckpointState | None:
        data = read_json(self.root / STATE_FILE)
        if data is None:
            return None
        state = CheckpointState.from_dict(data)
        if not self.path(state, MODEL_FILE).exists():
            raise RuntimeError(f"checkpoint {self.root / state.dir} named by {STATE_FILE} is missing")
        return state

    def path(self, state: CheckpointState, name: str) -> Path:
        return self.root / state.dir / name

    def save(
        self,
        model: OffPolicyAlgorithm,
        state: CheckpointState,
        with_buffer: bool,
        collection: Mapping[str, Any] | None = None,
        config: Mapping[str, Any] | None = None,
        episodes: Path | None = None,
    ) -> CheckpointState:
        """
        Write a checkpoint of ``model`` (with its replay buffer if ``with_buffer``, and the
        collection state ``collection`` if given) at ``state``.

        :param config: The run's config; its identity goes to ``run.json``.
        :param episodes: The run's ``episodes.csv``; its first ``state.csv_rows`` rows are copied in.

        :return: ``state`` with the folder, counter and timing filled in, as written to ``state.json``.
        """
        previous = read_json(self.root / STATE_FILE)
        counter = (int(previous["counter"]) if previous else 0) + 1
        name = f"ckpt-{counter:06d}"
        tmp = self.root / f".{name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        start = time.perf_counter()
        model.save(tmp / MODEL_FILE)
        if with_buffer:
            model.save_replay_buffer(tmp / BUFFER_FILE)
        if collection is not None:
            with open(tmp / COLLECTION_FILE, "wb") as file:
                data = {"format": COLLECTION_FORMAT, **collection}
                pickle.dump(data, file, protocol=pickle.HIGHEST_PROTOCOL)
        if config is not None:
            write_json_atomic(tmp / IDENTITY_FILE, {key: config_value(config, key) for key in COMPARED_CONFIG_KEYS})
        if episodes is not None and episodes.exists():
            lines = episodes.read_text().splitlines(keepends=True)[: state.csv_rows + 1]
            (tmp / EPISODES_FILE).write_text("".join(lines))
        # A kill after the rename but before state.json leaves this folder behind: replace it
        shutil.rmtree(self.root / name, ignore_errors=True)
        os.replace(tmp, self.root / name)
        written = dataclasses.replace(
            state,
            dir=name,
            counter=counter,
            buffer=with_buffer,
            collection=collection is not None,
            saved_at=time.time(),
            save_seconds=round(time.perf_counter() - start, 3),
        )
        write_json_atomic(self.root / STATE_FILE, written.to_dict())
        for entry in self.root.iterdir():
            if entry.name != name and entry.name.lstrip(".").startswith("ckpt-"):
                shutil.rmtree(entry, ignore_errors=True)
        return written

    def load_collection(self, state: CheckpointState) -> dict[str, Any]:
        """The collection state saved with ``state`` (``state.collection`` must be true)."""
        with open(self.path(state, COLLECTION_FILE), "rb") as file:
            collection = pickle.load(file)
        if collection.get("format") != COLLECTION_FORMAT:
            raise ValueError(
                f"{self.path(state, COLLECTION_FILE)} has format {collection.get('format')!r}, this version "
                f"reads {COLLECTION_FORMAT}"
            )
        return collection

    def check_identity(self, state: CheckpointState, config: Mapping[str, Any]) -> None:
        """
        Refuse a checkpoint of another run: its ``run.json`` must hold ``config``'s identity (or
        that of a run with fewer phases, which ``config`` extends). Checkpoints without one (written
        before it existed, inside their own run directory) pass.

        :raises ValueError: naming the settings that differ.
        """
        identity = read_json(self.path(state, IDENTITY_FILE))
        if identity is None:
            return
        differences = config_differences(identity, config)  # "stored": the checkpoint's
        if not differences or extends_protocol(identity, config):
            return
        details = "; ".join(differences)
        raise ValueError(
            f"the checkpoint in {self.root / state.dir} belongs to a run with other settings ({details}); "
            "use another checkpoint root, or delete that checkpoint to start the run over"
        )

    def restore_episodes(self, state: CheckpointState, episodes: Path) -> bool:
        """
        Bring ``episodes`` (the run's log) up to the checkpoint from the checkpoint's copy when it
        has fewer rows than the checkpoint (a fresh clone of results committed before it). The rows
        it has must be the copy's first rows: a log that disagrees is never overwritten.

        :return: Whether the log was restored.
        :raises ValueError: if the log disagrees with the checkpoint's copy.
        """
        copy = self.path(state, EPISODES_FILE)
        if not copy.exists() or count_rows(episodes) >= state.csv_rows:
            return False
        have = episodes.read_text().splitlines(keepends=True) if episodes.exists() else []
        have = [line for line in have if line.endswith("\n")]
        saved = copy.read_text().splitlines(keepends=True)
        if have and have != saved[: len(have)]:
            raise ValueError(
                f"{episodes} has {len(have) - 1} rows that differ from the checkpoint's copy ({copy}); "
                "it is left as it is: move it away to resume from the checkpoint, or delete the checkpoint"
            )
        tmp = episodes.with_name(f".{episodes.name}.restore.tmp")
        tmp.write_text("".join(saved))
        os.replace(tmp, episodes)
        return True

    def remove(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)
