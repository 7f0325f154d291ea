"""benchmarks/pomdp.py: its CSV, and a killed run going on from its last evaluation."""

import csv
from pathlib import Path

import pytest

pytest.importorskip("rl_zoo3")

REPO = Path(__file__).resolve().parents[1]
ENV = "PendulumNoVel-v1"
BUDGET = 800  # 4 evaluations of 200 steps, i.e. one per Pendulum episode
TINY_ALGOS = {  # fast versions of the benchmarked algorithms, through the same zoo entries
    "remaster": {"learning_starts": 100, "buffer_size": 2000, "batch_size": 2, "sequence_length": 8,
                 "policy_kwargs": "dict(level_sizes=(8, 4))"},
    "recurrentppo": {"n_envs": 1, "n_steps": 64, "batch_size": 32, "n_epochs": 1,
                     "policy_kwargs": "dict(lstm_hidden_size=8, enable_critic_lstm=False)"},
}  # fmt: skip


class Killed(Exception):
    """Stands for a kill of the process."""


@pytest.fixture
def pomdp(monkeypatch, load_script):
    module = load_script("benchmarks/pomdp.py")
    monkeypatch.setitem(module.BUDGETS, ENV, BUDGET)
    for label, params in TINY_ALGOS.items():
        algo = module.ALGOS[label]
        monkeypatch.setitem(module.ALGOS, label, module.Algo(algo.zoo_algo, params, algo.conf_file))
    return module


def benchmark(pomdp, tmp_path, label):
    pomdp.main(["--envs", ENV, "--algos", label, "--seeds", "3", "--n-evals", "4", "--eval-episodes", "1",
                "--n-eval-envs", "1", "--out", str(tmp_path / "pomdp.csv"),
                "--log-folder", str(tmp_path / "logs")])  # fmt: skip


def rows_of(tmp_path):
    with open(tmp_path / "pomdp.csv", newline="") as file:
        return list(csv.DictReader(file))


@pytest.mark.parametrize("label", ["remaster", "recurrentppo"])
def test_a_killed_run_goes_on_from_its_last_evaluation(pomdp, tmp_path, monkeypatch, label):
    # The kill comes after the evaluation at 400 steps is in the CSV and before its checkpoint is written:
    # the checkpoint is the one after 200 steps
    write_checkpoint, calls = pomdp.write_checkpoint, []

    def killed_at_the_second(folder, model, state):
        calls.append(state["timesteps"])
        if len(calls) == 2:
            raise Killed
        write_checkpoint(folder, model, state)

    monkeypatch.setattr(pomdp, "write_checkpoint", killed_at_the_second)
    with pytest.raises(Killed):
        benchmark(pomdp, tmp_path, label)
    checkpoint = pomdp.checkpoint_dir(tmp_path / "logs", ENV, label, 3)
    state = pomdp.read_checkpoint(checkpoint)
    # Taken at the first rollout start after the evaluation at 200 steps
    assert [int(row["timesteps"]) for row in rows_of(tmp_path)][-1] > state["last_eval"] == 200
    assert state["timesteps"] >= state["last_eval"]
    assert state["resumes"] == 0 and (checkpoint / "model.zip").is_file()
    assert (checkpoint / "replay_buffer.pkl").is_file() == (label == "remaster")
    assert (checkpoint / "vecnormalize.pkl").is_file()  # the zoo entry normalises

    # A checkpoint of other settings is refused, with the CSV untouched
    state_file = checkpoint / pomdp.CHECKPOINT_STATE
    good, before = state_file.read_text(), rows_of(tmp_path)
    state_file.write_text(good.replace('"budget": 800', '"budget": 900'))
    with pytest.raises(SystemExit, match="made with other settings"):
        benchmark(pomdp, tmp_path, label)
    assert rows_of(tmp_path) == before
    state_file.write_text(good)
    # A kill between write_checkpoint's renames leaves the checkpoint as .old: it is found there
    checkpoint.rename(checkpoint.with_name(checkpoint.name + ".old"))

    monkeypatch.setattr(pomdp, "write_checkpoint", write_checkpoint)
    resume_model, resumed = pomdp.resume_model, []

    def recorded(model, folder, seed):  # what the resumed run starts from
        model = resume_model(model, folder, seed)
        buffer = model.replay_buffer.size() if label == "remaster" else None
        resumed.append((model.seed, model.num_timesteps, buffer, model.get_vec_normalize_env().obs_rms.count))
        return model

    monkeypatch.setattr(pomdp, "resume_model", recorded)
    benchmark(pomdp, tmp_path, label)
    # The checkpoint's step counter, replay buffer and normalisation statistics, with a new seed
    ((seed, timesteps, buffer, normalized),) = resumed
    assert seed == pomdp.resume_seed(3, 1) and timesteps == state["timesteps"]
    if label == "remaster":  # every step taken (the checkpoint comes between two rollouts)
        assert buffer == timesteps
    assert normalized == pytest.approx(timesteps, abs=2)  # not a new VecNormalize's 1e-4
    rows = rows_of(tmp_path)
    steps = [int(row["timesteps"]) for row in rows]
    # One row per evaluation: the rows after the checkpoint were dropped and evaluated again
    assert steps[0] == 0 and steps[-1] >= BUDGET and steps == sorted(set(steps)) and len(steps) == 5
    assert {(row["env"], row["algo"], row["seed"]) for row in rows} == {(ENV, label, "3")}
    walls = [float(row["wall_minutes"]) for row in rows]
    assert walls == sorted(walls)  # the earlier session's training time counts on
    assert not checkpoint.exists()  # removed when the run finished
    zoo_logs = sorted(path.name for path in (tmp_path / "logs" / label / "seed_3").glob("*/*"))
    assert zoo_logs == [f"{ENV}_1", f"{ENV}_2"]  # the resume's zoo logs in the next folder

    benchmark(pomdp, tmp_path, label)  # finished: skipped
    assert rows_of(tmp_path) == rows


def test_a_killed_run_without_a_checkpoint_starts_again(pomdp, tmp_path, monkeypatch):
    def killed(folder, model, state):
        raise Killed

    write_checkpoint = pomdp.write_checkpoint
    monkeypatch.setattr(pomdp, "write_checkpoint", killed)
    with pytest.raises(Killed):
        benchmark(pomdp, tmp_path, "remaster")
    assert [row["timesteps"] for row in rows_of(tmp_path)] == ["0", "200"]  # evaluated, never checkpointed
    monkeypatch.setattr(pomdp, "write_checkpoint", write_checkpoint)
    monkeypatch.setitem(pomdp.BUDGETS, ENV, 400)
    benchmark(pomdp, tmp_path, "remaster")
    assert [int(row["timesteps"]) for row in rows_of(tmp_path)] == [0, 100, 200, 300, 400]


def test_a_run_held_by_another_process_is_skipped(pomdp, tmp_path, capsys):
    with pomdp.run_lock(tmp_path / "logs", ENV, "remaster", 3) as acquired:
        assert acquired
        benchmark(pomdp, tmp_path, "remaster")  # the same run: skipped, its rows untouched
        with pomdp.run_lock(tmp_path / "logs", ENV, "remaster", 3) as again:
            assert not again
    assert "running in another process, skipped" in capsys.readouterr().out
    assert not (tmp_path / "pomdp.csv").exists()


def write_evaluations(pomdp, path, evaluations):
    """A benchmark CSV of (algo, seed, timesteps, mean_return) evaluations on ENV (a minute per 100 steps)."""
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=pomdp.COLUMNS)
        writer.writeheader()
        for algo, seed, steps, mean_return in evaluations:
            writer.writerow(dict(env=ENV, algo=algo, seed=seed, timesteps=steps, mean_return=mean_return,
                                 std_return=1.0, wall_minutes=steps / 100))  # fmt: skip


def test_the_table_of_final_returns(pomdp, tmp_path):
    from scipy import stats

    finals = {"remaster": [-170.0, -180.0, -175.0], "recurrentppo": [-300.0, -200.0]}
    offsets = {"remaster": [10.0, 0.0, 20.0], "recurrentppo": [50.0, -50.0]}  # of the 4 late ones before the last
    evaluations = []
    for algo, returns in finals.items():
        jitter = 16 if algo == "recurrentppo" else 0  # PPO evaluates at the end of a rollout, off the grid
        for seed, (value, offset) in enumerate(zip(returns, offsets[algo])):
            evaluations += [(algo, seed, steps + jitter, -1000.0) for steps in range(0, 400, 100)]
            evaluations += [(algo, seed, steps + jitter, value + offset) for steps in range(400, BUDGET, 100)]
            evaluations.append((algo, seed, BUDGET, value))
    evaluations.append(("remaster-lstm", 0, BUDGET // 2, 0.0))  # unfinished: not in the table
    write_evaluations(pomdp, tmp_path / "pomdp.csv", evaluations)
    lines = pomdp.table(tmp_path / "pomdp.csv").splitlines()
    p = stats.ttest_ind(finals["remaster"], finals["recurrentppo"], equal_var=False).pvalue
    # The late means: the last 5 evaluations, the final and 4 at final + offset
    late_p = stats.ttest_ind([-162.0, -180.0, -159.0], [-260.0, -240.0], equal_var=False).pvalue
    assert lines[0].startswith(f"| {ENV}, 800 steps |")
    assert (f"| remaster | -175.0 ± 2.9 (n = 3) | -170.0 (0), -180.0 (1), -175.0 (2) | 8, 8, 8 | {p:.2f} |"
            f" -167.0 ± 6.6 ({late_p:.2f}) |") in lines  # fmt: skip
    assert "| recurrentppo | -250.0 ± 50.0 (n = 2) | -300.0 (0), -200.0 (1) | 8, 8 | - | -250.0 ± 10.0 |" in lines
    assert not any("remaster-lstm" in line for line in lines)
    assert "| RecurrentPPO, the RL Zoo's `benchmark.md` | -217.9 ± 140.1 (std) | | | | |" in lines


def test_the_curves_leave_out_unfinished_runs(pomdp, tmp_path, capsys):
    evaluations = [("remaster", seed, steps, -steps) for seed, last in ((0, BUDGET), (1, BUDGET), (2, BUDGET // 2))
                   for steps in (0, BUDGET // 2, last)]  # fmt: skip
    write_evaluations(pomdp, tmp_path / "pomdp.csv", evaluations)
    pomdp.plot(tmp_path / "pomdp.csv", tmp_path / "pomdp.png")
    assert (tmp_path / "pomdp.png").stat().st_size > 0
    assert f"left out, unfinished: {ENV} remaster 2" in capsys.readouterr().out


def test_a_variant_runs_with_its_params_into_its_own_csv_and_logs(pomdp, tmp_path):
    import yaml

    with pytest.raises(SystemExit):  # the default CSV holds the benchmark's three algorithms only
        pomdp.main(["--algos", "remaster", "--params", "discount_k:0.05"])
    out = tmp_path / "variant.csv"
    pomdp.main(["--envs", ENV, "--algos", "remaster", "--seeds", "3", "--n-evals", "4", "--eval-episodes", "1",
                "--n-eval-envs", "1", "--params", "discount_k:0.05", "--out", str(out)])  # fmt: skip
    with open(out, newline="") as file:
        assert [int(row["timesteps"]) for row in csv.DictReader(file)] == [0, 200, 400, 600, 800]
    (config,) = (tmp_path / "variant_logs" / "remaster" / "seed_3").glob(f"remaster/{ENV}_1/{ENV}/config.yml")
    hyperparams = dict(yaml.unsafe_load(config.read_text()))
    assert hyperparams["discount_k"] == 0.05  # over the zoo file's entry
    assert hyperparams["sequence_length"] == 8  # and the algorithm's own -params kept
