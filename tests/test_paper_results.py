"""The regeneration command of docs/results.md (examples/paper_results.py), end to end; its metrics
and tables are tested in test_reporting.py."""

import csv
import math
from pathlib import Path

import numpy as np
import pytest
from test_experiments import TINY, TINY_PROTOCOL
from torch.utils.tensorboard import SummaryWriter

from remaster_lab.experiments.run_dir import read_episode_log
from remaster_lab.experiments.runner import run_experiment
from remaster_lab.reporting.metrics import DIAGNOSTIC_TAGS

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def paper_results(load_script):
    return load_script("examples/paper_results.py")


def test_the_page_is_generated_from_runs(tmp_path, paper_results):
    for variant, seed in (("remaster", 0), ("remaster", 1), ("lstm", 0), ("control", 0)):
        assert (
            run_experiment(variant, seed, tmp_path / "runs", protocol=TINY_PROTOCOL, overrides=TINY).status
            == "finished"
        )
    # The tiny runs end before their first TensorBoard dump (every 10 episodes): log one run's updates
    # here, one dump per episode, valued at its env step, none in phase 2
    run_dir = tmp_path / "runs" / "remaster" / "seed_0"
    log = read_episode_log(run_dir / "episodes.csv")
    writer = SummaryWriter(str(run_dir / "tb"))
    for timesteps, phase in zip(log["timesteps"], log["phase"]):
        if phase != 2:
            for tag in DIAGNOSTIC_TAGS.values():
                writer.add_scalar(tag, float(timesteps), int(timesteps))
    writer.close()
    # The reliability study's own folders: its baseline arm is seed 7 there, not the page's runs
    seven = run_experiment("remaster", 7, tmp_path / "baseline", protocol=TINY_PROTOCOL, overrides=TINY)
    assert seven.status == "finished"
    doc = tmp_path / "results.md"
    discussion = tmp_path / "discussion.md"
    discussion.write_text("## Discussion\n\nHand-written.\n")
    code = paper_results.main(
        [
            "--results", str(tmp_path / "runs"), "--out", str(tmp_path / "out"), "--doc", str(doc),
            "--discussion", str(discussion), "--consistency-episodes", "4", "--clamp-episodes", "2",
            "--allow-overrides", "--reliability", str(tmp_path / "reliability"),
            "--reliability-baseline", str(tmp_path / "baseline"),
        ]
    )
    assert code == 0
    page = doc.read_text()
    # The header names the runs' folder and how they depart from the paper's settings, and whose runs
    assert f"from the runs in `{tmp_path / 'runs'}`" in page
    assert "at the paper's settings (the `ReMASTER` defaults, `docs/experiments.md`) except `overrides {" in page
    assert "ReMASTER seeds 0, 1)" in page and "(LSTM seed 0)" in page  # its own level sizes: another change
    assert "; not the paper's protocol (its phases are in its config.json)" in page  # every departure
    # The study's section takes its baseline from its own folders, not from --results
    assert "## Why agents collapse" in page and "| baseline | 7 |" in page and "| baseline | 0 |" not in page
    with open(tmp_path / "reliability" / "summary.csv", newline="") as file:
        assert [(row["arm"], row["seed"]) for row in csv.DictReader(file)] == [("baseline", "7")]
    for heading in ("## The paper's claims against ours", "## Success rate", "Table 1", "## Discussion"):
        assert heading in page
    assert "| ReMASTER | 2 | 2 | 2 | 0, 1 |" in page  # two seeds finished every phase
    assert "fresh weights with the same schedule (`control`)" in page  # the control claim row
    assert "## Training diagnostics" in page and "![training diagnostics]" in page
    with open(tmp_path / "out" / "training_diagnostics.csv", newline="") as file:
        diagnostics = list(csv.DictReader(file))
    assert [(row["variant"], row["seed"], row["phase"]) for row in diagnostics] == [
        ("remaster", "0", str(p)) for p in (1, 2, 3)
    ]
    for row in diagnostics:  # the mean of the dumps in the last 20% of the phase's steps, from its start
        phase = int(row["phase"])
        start = log["timesteps"][log["phase"] < phase].max(initial=0)
        end = log["timesteps"][log["phase"] == phase].max()
        dumps = [t for t in log["timesteps"][log["phase"] == phase] if t > end - 0.2 * (end - start)]
        if phase == 2:
            assert math.isnan(float(row["actor_loss"])) and row["n_dumps"] == "0"
        else:
            assert float(row["actor_loss"]) == pytest.approx(np.mean(dumps)) and int(row["n_dumps"]) == len(dumps)
    assert "| ReMASTER | 0 | 2 | - | - | - | - | 0 |" in page  # no dumps: no numbers
    for name in ("success_rate.png", "success_rate_final.md", "learning_speed.csv", "runs.csv",
                 "consistency_per_agent.csv", "training_diagnostics.png"):
        assert (tmp_path / "out" / name).exists(), name
    rows = (tmp_path / "out" / "consistency_per_agent.csv").read_text().splitlines()
    # 3 phases x (2 ReMASTER agents x 2 levels + 1 LSTM level); the control run is not one of Table 1's
    assert len(rows) == 1 + 3 * (2 * 2 + 1)
    # Every figure the page links exists
    for link in [part.split(")")[0] for part in page.split("](")[1:]]:
        assert (doc.parent / link).exists(), link


def test_the_committed_results_regenerate(tmp_path, paper_results):
    """The curves and success tables from the runs in the repository (the analyses are slower): the
    page of the defaults from its default folder, and the port's replay's, whose replay it names."""
    defaults, port = REPO / "results" / "reliability" / "original_replay", REPO / "results" / "protocol"
    if not any(defaults.rglob("episodes.csv")) or not any(port.rglob("episodes.csv")):
        pytest.skip("no runs committed")
    doc = tmp_path / "results.md"
    # Without the study's section, which would rewrite the checkout's results/reliability/summary.csv
    # (test_reliability.py tests it)
    assert paper_results.main(["--out", str(tmp_path / "out"), "--doc", str(doc), "--skip-analyses",
                               "--skip-reliability"]) == 0
    page = doc.read_text()
    assert "| ReMASTER |" in page and "from the runs in `results/reliability/original_replay`" in page
    assert "at the paper's settings (the `ReMASTER` defaults" in page and "except `" not in page
    assert paper_results.main(["--results", str(port), "--out", str(tmp_path / "port"), "--doc", str(doc),
                               "--skip-analyses", "--skip-reliability", "--allow-overrides"]) == 0
    page = doc.read_text()
    assert "from the runs in `results/protocol`" in page and "except `the replay {'replay_buffer_kwargs'" in page


def test_a_page_without_the_reliability_study(tmp_path, paper_results):
    """--skip-reliability: a page of one folder's runs only (e.g. a reliability arm's relearning runs)."""
    assert run_experiment("remaster", 0, tmp_path / "runs", protocol=TINY_PROTOCOL, overrides=TINY).status == "finished"
    doc = tmp_path / "results.md"
    assert paper_results.main(["--results", str(tmp_path / "runs"), "--out", str(tmp_path / "out"), "--doc", str(doc),
                               "--skip-analyses", "--allow-overrides", "--skip-reliability",
                               "--discussion", str(tmp_path / "none.md")]) == 0
    page = doc.read_text()
    assert "(every run)" in page  # the one change, which every run has
    assert "## Why agents collapse" not in page
