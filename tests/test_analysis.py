"""Analyses of the learned hierarchy: recording, consistency, PCA, activity, clamping, and their commands."""

import json
import os
import re
import subprocess
import sys
from itertools import combinations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.monitor import Monitor

from remaster_lab.analysis import commands
from remaster_lab.analysis.__main__ import main
from remaster_lab.analysis.clamping import (
    average_segment_states,
    dwell_target,
    first_target_reached,
    make_scenes,
    segment_midpoints,
)
from remaster_lab.analysis.consistency import (
    normalise_time,
    normalised_time_knots,
    profile_consistency,
    recording_consistency,
)
from remaster_lab.analysis.recording import EpisodeRecording, RecordEpisodesCallback, record_episodes
from sb3_remaster import ReMASTER

SMALL = dict(learning_starts=64, buffer_size=4000, sequence_length=8, batch_size=4)
# Large targets make a barely trained agent complete the sequence, so every command has data
EASY = {"sequence": "RGB", "target_radius": 3.0}


def assert_positions_match_observations(ep):
    """p_t is where o_t was seen: o_t[0] = exp(-d_R / 3) (the default obs_scale)."""
    d_red = np.linalg.norm(ep["positions"][:-1] - ep["targets"][0], axis=1)
    np.testing.assert_allclose(ep["observations"][:, 0], np.exp(-d_red / 3.0), atol=1e-5)


def tiny_model(seed: int = 0, **kwargs) -> ReMASTER:
    return ReMASTER(
        "MtsrnnPolicy",
        gym.make("SequentialTargets-v0"),
        policy_kwargs=dict(level_sizes=(12, 6)),
        seed=seed,
        **{**SMALL, **kwargs},
    )


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    model = tiny_model()
    model.learn(total_timesteps=300)
    path = tmp_path_factory.mktemp("model") / "tiny"
    model.save(path)
    return str(path) + ".zip"


@pytest.fixture(scope="module")
def easy_recording_path(model_path, tmp_path_factory):
    path = str(tmp_path_factory.mktemp("rec") / "easy.npz")
    assert (
        main(["record", model_path, "--out", path, "--episodes", "12", "--env-kwargs", json.dumps(EASY)]) == 0
    )
    return path


# ----- consistency -------------------------------------------------------------------------------
def brute_force_consistency(profiles):
    per_neuron = []
    for k in range(profiles.shape[1]):
        sims = [
            np.dot(profiles[i, k], profiles[j, k])
            / np.linalg.norm(profiles[i, k])
            / np.linalg.norm(profiles[j, k])
            for i, j in combinations(range(profiles.shape[0]), 2)
        ]
        per_neuron.append(np.mean(sims))
    return float(np.mean(per_neuron))


def test_consistency_of_identical_profiles_is_one():
    rng = np.random.default_rng(0)
    one = rng.standard_normal((1, 8, 30))
    value, per_neuron = profile_consistency(np.repeat(one, 20, axis=0))
    assert value == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(per_neuron, 1.0, atol=1e-9)
    # Cosine similarity ignores each episode's scale
    scaled = np.repeat(one, 5, axis=0) * rng.uniform(0.1, 3.0, size=(5, 1, 1))
    assert profile_consistency(scaled)[0] == pytest.approx(1.0, abs=1e-9)


def test_consistency_of_independent_noise_is_about_zero():
    rng = np.random.default_rng(1)
    value, _ = profile_consistency(rng.standard_normal((60, 30, 30)))
    assert abs(value) < 0.03


def test_consistency_matches_pairwise_definition():
    rng = np.random.default_rng(2)
    profiles = rng.standard_normal((7, 5, 30)) + 0.5
    assert profile_consistency(profiles)[0] == pytest.approx(brute_force_consistency(profiles), abs=1e-10)
    centred = profiles - profiles.mean(axis=2, keepdims=True)
    assert profile_consistency(profiles, center=True)[0] == pytest.approx(
        brute_force_consistency(centred), abs=1e-10
    )


def test_consistency_leaves_out_zero_profiles():
    rng = np.random.default_rng(3)
    profiles = np.repeat(rng.standard_normal((1, 3, 30)), 4, axis=0)
    profiles[0, 0] = 0.0  # no direction: left out of neuron 0's pairs
    profiles[:, 2] = 0.0  # no usable profile at all: NaN, left out of the mean
    value, per_neuron = profile_consistency(profiles)
    assert per_neuron[0] == pytest.approx(1.0) and per_neuron[1] == pytest.approx(1.0)
    assert np.isnan(per_neuron[2])
    assert value == pytest.approx(1.0)
    assert np.isnan(profile_consistency(np.zeros((3, 2, 30)))[0])


def test_time_normalisation_puts_reaches_at_10_20_30():
    np.testing.assert_array_equal(normalised_time_knots(3), [1, 10, 20, 30])
    reaches = (7, 15, 40)
    steps = np.arange(41, dtype=float)  # the value is the step itself
    out = normalise_time(np.stack([steps, 2 * steps], axis=1), reaches)
    assert out.shape == (30, 2)
    assert out[0, 0] == 0.0  # t_norm = 1: the first step
    assert (out[9, 0], out[19, 0], out[29, 0]) == reaches  # t_norm = 10, 20, 30: the reaches
    assert np.all(np.diff(out[:, 0]) >= 0)
    np.testing.assert_allclose(out[:, 1], 2 * out[:, 0])
    # Linear in between: t_norm = 15 is halfway between the first and the second reach
    assert out[14, 0] == pytest.approx(11.0)
    # Degenerate reaches (at step 0, or two at once) are constant stretches, not errors
    flat = normalise_time(steps[:5], (0, 0, 4))
    assert flat[9] == 0.0 and flat[29] == 4.0
    with pytest.raises(ValueError):
        normalise_time(steps[:5], (1, 7, 9))


def synthetic_recording(profile_noise: float, n_episodes: int = 6, seed: int = 0) -> EpisodeRecording:
    """Episodes of different lengths whose c follow one template in normalised time (plus noise)."""
    rng = np.random.default_rng(seed)
    s_axis = np.arange(1, 31)[:, None]
    template = np.sin(s_axis * rng.uniform(0.05, 0.3, 4) + rng.uniform(0, 6.3, 4))  # smooth, (30, 4)
    episodes = []
    for e in range(n_episodes):
        reaches = np.cumsum(rng.integers(10, 25, size=3)) - 1
        length = int(reaches[-1]) + 1
        # Real step t has normalised time s(t): invert the knots
        s = np.interp(np.arange(length), np.concatenate([[0], reaches]), [1, 10, 20, 30])
        c_high = np.stack([np.interp(s, np.arange(1, 31), template[:, k]) for k in range(4)], axis=1)
        c_high += profile_noise * rng.standard_normal(c_high.shape)
        c_low = rng.standard_normal((length, 3))
        rewards = np.zeros(length)
        rewards[reaches] = 1.0
        episodes.append(
            dict(
                c=[c_low, c_high],
                u=[c_low, c_high],
                actions=np.zeros((length, 2)),
                means=np.zeros((length, 2)),
                values=np.zeros((length, 2)),
                rewards=rewards,
                observations=np.zeros((length, 12)),
                positions=rng.uniform(0, 15, (length + 1, 2)),
                headings=np.zeros(length + 1),
                targets=rng.uniform(5.5, 9.5, (3, 2)),
                reach_steps=reaches,
                success=length <= 50,
                terminated=True,
                episode_index=10 * e,
                scene_seed=e,
            )
        )
    meta = dict(sequence="RGB", level_sizes=[3, 4], variant="ReMASTER", phase="RGB", agent="synthetic")
    return EpisodeRecording.from_episodes(episodes, meta)


def test_recording_consistency_on_synthetic_episodes(tmp_path):
    rec = synthetic_recording(profile_noise=0.0)
    result = recording_consistency(rec, select="completed")
    assert result["n_episodes"] == 6
    assert result["levels"]["high"] > 0.99  # the same template in normalised time, whatever the lengths
    assert abs(result["levels"]["low"]) < 0.2  # independent noise
    # The command writes the table in the paper's layout, from two "agents"
    paths = []
    for seed in (0, 1):
        paths.append(synthetic_recording(0.05, seed=seed).save(tmp_path / f"agent{seed}.npz"))
    out = tmp_path / "out"
    assert main(["consistency", *paths, "--select", "completed", "--out-dir", str(out)]) == 0
    table = (out / "consistency_table.md").read_text()
    assert "ReMASTER (high level)" in table and "paper 0.95 ± 0.02" in table and "[2]" in table
    rows = (out / "consistency_table.csv").read_text().splitlines()
    assert rows[0].startswith("variant,level,phase,n_agents,mean,std")
    assert len(rows) == 3  # high and low level of one variant in one phase
    assert (out / "consistency.png").stat().st_size > 0


# ----- recording ---------------------------------------------------------------------------------
def test_recording_layout_and_round_trip(tmp_path):
    model = tiny_model()
    rec = record_episodes(model, EASY, n_episodes=5, seed=3, batch_size=2)
    assert rec.n_episodes == 5 and rec.n_levels == 2
    assert [c.shape[1] for c in rec.c] == [12, 6]
    assert len(rec.positions) == len(rec.rewards) + 5
    for e in range(5):
        ep = rec.episode(e)
        reaches = ep["reach_steps"][ep["reach_steps"] >= 0]
        assert np.all(ep["rewards"][reaches] > 0)  # a reach is the step whose reward paid the target
        if rec.completed[e]:
            assert reaches[-1] == len(ep["rewards"]) - 1
        assert_positions_match_observations(ep)
        assert ep["scene_seed"] == 3 + e
    # The same seed gives the same scenes and the same episodes, in batches of any size
    again = record_episodes(model, EASY, n_episodes=5, seed=3, batch_size=5)
    np.testing.assert_array_equal(again.targets, rec.targets)
    np.testing.assert_array_equal(
        again.positions[again.position_steps(0)][0], rec.positions[rec.position_steps(0)][0]
    )
    path = rec.save(tmp_path / "rec")
    assert path.endswith(".npz")
    loaded = EpisodeRecording.load(path)
    for name in ("episode_offsets", "actions", "positions", "reach_steps", "success", "targets"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(rec, name))
    for level in range(2):
        np.testing.assert_array_equal(loaded.c[level], rec.c[level])
        np.testing.assert_array_equal(loaded.u[level], rec.u[level])
    assert loaded.meta["sequence"] == "RGB" and loaded.meta["variant"] == "ReMASTER"
    with np.load(path, allow_pickle=False) as data:  # plain arrays, no pickle
        assert "c1" in data and "episode_offsets" in data


def test_deterministic_recording_is_repeatable():
    model = tiny_model()
    a = record_episodes(model, {}, n_episodes=2, seed=0, deterministic=True, max_steps=20)
    b = record_episodes(model, {}, n_episodes=2, seed=0, deterministic=True, max_steps=20)
    np.testing.assert_array_equal(a.c[1], b.c[1])
    np.testing.assert_array_equal(a.actions, b.actions)
    assert np.all(a.lengths == 20)


def test_clamped_high_level_is_bit_identical_while_low_level_runs():
    model = tiny_model()
    rng = np.random.default_rng(0)
    c_high = np.tanh(rng.standard_normal(6)).astype(np.float32)
    u_high = rng.standard_normal(6).astype(np.float32)
    rec = record_episodes(model, {}, n_episodes=3, seed=0, clamp={1: (c_high, u_high)}, max_steps=30)
    assert len(rec.c[1]) == 90
    assert np.all(rec.c[1] == c_high[None, :]) and np.all(rec.u[1] == u_high[None, :])
    assert np.std(rec.c[0], axis=0).min() > 0  # the low level still runs
    assert rec.meta["clamp_level"] == 1
    with pytest.raises(ValueError):
        record_episodes(model, {}, n_episodes=1, clamp={1: (c_high[:3], u_high[:3])})
    lstm = ReMASTER(
        "MtsrnnPolicy", "SequentialTargets-v0", policy_kwargs=dict(rnn_type="lstm", level_sizes=(8,)), **SMALL
    )
    with pytest.raises(ValueError, match="MTSRNN"):
        record_episodes(lstm, {}, n_episodes=1, clamp={0: (np.zeros(8), np.zeros(8))})
    assert record_episodes(lstm, {}, n_episodes=1, max_steps=5).meta["variant"] == "LSTM"


def test_state_layout_from_the_core_names():
    # c and u come from the core's named state: deterministic, the MTSRNN's c is tanh(u) at every level
    rec = record_episodes(tiny_model(), {}, n_episodes=2, seed=0, deterministic=True, max_steps=10)
    for level in range(2):
        np.testing.assert_allclose(rec.c[level], np.tanh(rec.u[level]), atol=1e-6)
    # The LSTM's c0 is its output h = o * tanh(cell), u0 its cell state
    lstm = ReMASTER(
        "MtsrnnPolicy", "SequentialTargets-v0", policy_kwargs=dict(rnn_type="lstm", level_sizes=(8,)), **SMALL
    )
    rec = record_episodes(lstm, {}, n_episodes=2, seed=0, deterministic=True, max_steps=10)
    assert np.all(np.abs(rec.c[0]) <= np.abs(np.tanh(rec.u[0])) + 1e-6)
    head = lstm.policy.action_head  # the means are the policy head on the output
    means = np.tanh(rec.c[0] @ head.weight.detach().numpy().T + head.bias.detach().numpy())
    np.testing.assert_allclose(rec.means, means, atol=1e-5)


def test_recording_geometry_from_the_env(tmp_path):
    rec = record_episodes(tiny_model(), EASY, n_episodes=1, seed=0, max_steps=5)
    assert rec.meta["target_radius"] == 3.0 and rec.meta["field_size"] == 15.0
    loaded = EpisodeRecording.load(rec.save(tmp_path / "easy"))
    assert (loaded.field_size, loaded.target_radius) == (15.0, 3.0)
    # Recordings from before the geometry was stored: the env's, with the recorded env arguments
    old = synthetic_recording(0.0, n_episodes=2)
    assert "target_radius" not in old.meta and (old.field_size, old.target_radius) == (15.0, 0.4)
    old.meta["env_kwargs"] = {"target_radius": 2.0, "field_size": 12.0}
    old._cache.clear()
    assert (old.field_size, old.target_radius) == (12.0, 2.0)


def test_analysis_uses_only_the_public_policy_contract():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    sources = [os.path.join(root, "remaster_lab", package, name)
               for package in ("analysis", "reporting")
               for name in os.listdir(os.path.join(root, "remaster_lab", package)) if name.endswith(".py")]
    for path in sources + [os.path.join(root, "examples", "paper_results.py")]:
        text = open(path).read()
        for pattern in (r"policy\._", r"core\._", r"model\._", r'getattr\(\w*policy, "rnn_type"'):
            assert not re.search(pattern, text), (path, pattern)


def test_segment_midpoints_and_clamp_states():
    np.testing.assert_array_equal(segment_midpoints([10, 20, 31]), [5, 15, 26])
    rec = synthetic_recording(0.0, n_episodes=4)
    c, u, n, _ = average_segment_states(rec, level=1, select="completed")
    assert n == 4 and c.shape == (3, 4)
    expected = np.mean(
        [rec.c[1][rec.episode_offsets[e] + segment_midpoints(rec.reach_steps[e])] for e in range(4)], axis=0
    )
    np.testing.assert_allclose(c, expected, rtol=1e-6)


def test_first_target_reached_and_scenes():
    targets = np.array([[7.0, 7.0], [9.0, 7.0], [7.0, 9.0]])
    path = np.array([[1.0, 1.0], [8.0, 6.0], [8.9, 7.1], [7.0, 7.0]])
    assert first_target_reached(path, targets) == ("G", 2)
    assert first_target_reached(path[:2], targets) == ("none", -1)
    # Through G on the way, then circling B: B is where it dwells
    circling = np.concatenate([path[:3], [[7.0, 8.5], [7.5, 9.2], [6.6, 9.3], [7.1, 8.8]]])
    assert first_target_reached(circling, targets)[0] == "G"
    assert dwell_target(circling, targets) == "B"
    assert dwell_target(np.array([[1.0, 1.0], [2.0, 1.0]]), targets) == "none"
    scenes = make_scenes(4, seed=5)
    assert len(scenes) == 4
    for scene in scenes:
        robot = np.asarray(scene["robot"][:2])
        assert all(np.linalg.norm(robot - np.asarray(p)) >= 1.0 for p in scene["targets"].values())
    env = gym.make("SequentialTargets-v0")
    _, info = env.reset(options=scenes[0])
    assert info["robot_position"] == pytest.approx(scenes[0]["robot"][:2])


@pytest.mark.parametrize("mode", ["training", "rollout"])
def test_record_episodes_callback(tmp_path, mode):
    # In "training" mode no update runs (long warm-up), so the final weights still map c to the recorded means
    params = {**SMALL, "learning_starts": 10_000} if mode == "training" else SMALL
    model = ReMASTER(
        "MtsrnnPolicy",
        Monitor(gym.make("SequentialTargets-v0", **EASY)),
        policy_kwargs=dict(level_sizes=(12, 6)),
        seed=0,
        **params,
    )
    path = tmp_path / "during_training.npz"
    callback = RecordEpisodesCallback(2, path, mode=mode, save_every=2)
    model.learn(total_timesteps=400, callback=callback)
    rec = EpisodeRecording.load(path)
    assert rec.n_episodes >= 2
    assert np.all(rec.episode_index % 2 == 0)
    assert rec.sequence == "RGB" and rec.meta["target_radius"] == 3.0  # the training env's
    for e in range(rec.n_episodes):
        ep = rec.episode(e)
        reaches = ep["reach_steps"][ep["reach_steps"] >= 0]
        assert np.all(ep["rewards"][reaches] > 0)
        assert len(ep["positions"]) == len(ep["rewards"]) + 1
        assert_positions_match_observations(ep)
    if mode == "training":
        # The recorded training episodes are those the Monitor counted, step for step
        lengths = [int(info["l"]) for info in model.ep_info_buffer]
        assert list(rec.lengths) == lengths[0 : 2 * rec.n_episodes : 2]
        # The recorded low-level c is what produced the policy means, and the executed actions are
        # those means plus the OU exploration noise (nonzero, bounded by its clip)
        head = model.policy.action_head
        means = np.tanh(rec.c[0] @ head.weight.detach().numpy().T + head.bias.detach().numpy())
        np.testing.assert_allclose(rec.means, means, atol=1e-5)
        deviation = np.abs(rec.actions - rec.means)
        assert (
            deviation.max() > 0
            and deviation.max()
            <= model.ou_clip * (model.action_noise_scale + model.action_noise_floor) + 1e-4
        )


# ----- commands ----------------------------------------------------------------------------------
def test_record_command(model_path, easy_recording_path):
    rec = EpisodeRecording.load(easy_recording_path)
    assert rec.n_episodes == 12 and rec.completed.any()
    assert rec.meta["agent"] == "tiny"
    assert os.path.exists(easy_recording_path[: -len(".npz")] + "_episodes.csv")


def test_consistency_command_on_a_model(model_path, tmp_path, capsys):
    # A model is recorded first; a barely trained agent has few successes: the output says what it used
    out = tmp_path / "c"
    args = [
        "consistency",
        model_path,
        "--record-episodes",
        "8",
        "--env-kwargs",
        json.dumps(EASY),
        "--out-dir",
        str(out),
    ]
    assert main(args) == 0
    for name in (
        "consistency_per_agent.csv",
        "consistency_table.csv",
        "consistency_table.md",
        "consistency.png",
    ):
        assert (out / name).stat().st_size > 0
    assert "recorded episodes" in (out / "consistency_per_agent.csv").read_text()


def test_pca_command(easy_recording_path, tmp_path):
    out = tmp_path / "p"
    assert main(["pca", easy_recording_path, "--episodes", "4", "--out-dir", str(out)]) == 0
    assert (out / "pca.png").stat().st_size > 0
    header = (out / "pca.csv").read_text().splitlines()[0]
    assert header.split(",")[:5] == ["episode", "step", "subgoal", "distance_to_subgoal", "closeness"]
    assert "high_pc1" in header and "low_pc2" in header
    assert (out / "pca_variance.csv").exists()


def test_activity_command(easy_recording_path, tmp_path):
    out = tmp_path / "a"
    assert main(["activity", easy_recording_path, "--episodes", "3", "--out-dir", str(out)]) == 0
    assert (out / "activity.png").stat().st_size > 0
    header = (out / "activity.csv").read_text().splitlines()[0]
    assert "high_c6" in header and "high_c7" not in header and "low_c7" in header and "a1" in header
    assert (
        main(["activity", easy_recording_path, "--neurons", "2", "--pick", "variable", "--out-dir", str(out)])
        == 0
    )
    header = (out / "activity.csv").read_text().splitlines()[0].split(",")
    assert (
        sum(h.startswith("low_c") for h in header) == 2 and sum(h.startswith("high_c") for h in header) == 2
    )


@pytest.mark.parametrize("level", ["high", "low"])
def test_clamp_command(model_path, easy_recording_path, tmp_path, level):
    out = tmp_path / f"clamp_{level}"
    args = [
        "clamp",
        model_path,
        "--recording",
        easy_recording_path,
        "--level",
        level,
        "--episodes",
        "4",
        "--scenes",
        "3",
        "--max-steps",
        "40",
        "--env-kwargs",
        json.dumps(EASY),
        "--select",
        "completed",
        "--out-dir",
        str(out),
    ]
    assert main(args) == 0
    assert (out / "clamp_trajectories.png").stat().st_size > 0
    lines = (out / "clamp_summary.csv").read_text().splitlines()
    assert lines[0].startswith("condition,clamped_level,clamp_target,n_episodes,fraction_first_is_target")
    assert len(lines) == 1 + 4  # unclamped + one clamp per sub-goal
    states = np.load(out / "clamp_states.npz")
    level_index = 1 if level == "high" else 0
    assert states["c"].shape == (3, (12, 6)[level_index]) and int(states["level"]) == level_index
    clamped = EpisodeRecording.load(out / "clamp_episodes_2.npz")  # clamp 2: sub-goal G
    assert np.all(clamped.c[level_index] == states["c"][1][None, :])


def test_commands_return_their_results(model_path, easy_recording_path, tmp_path):
    out = str(tmp_path / "p")
    result = commands.pca(easy_recording_path, out, episodes=4)
    assert isinstance(result, commands.PcaResult) and result.n_episodes == 4
    assert len(open(result.csv_path).read().splitlines()) == 1 + len(result.rows)
    assert [row["level"] for row in result.variance_rows] == ["low", "high"]
    clamped = commands.clamp(
        model_path, level="low", out_dir=str(tmp_path / "c"), env_kwargs=EASY, recording=easy_recording_path,
        select="completed", episodes=2, scenes=2, max_steps=20,
    )
    assert isinstance(clamped, commands.ClampResult) and clamped.level == 0 and clamped.c.shape == (3, 12)
    assert len(clamped.rows) == 4 and len(clamped.recordings) == 4
    assert clamped.files[0].endswith("clamp_trajectories.png")
    assert all(os.path.exists(path) for path in clamped.files)
    assert clamped.summary_lines()[0].startswith("not clamped")
    # An input the analysis cannot use: an error, and the command line exits with its message
    with pytest.raises(commands.AnalysisError, match="--level"):
        commands.clamp(model_path, level="2", recording=easy_recording_path)
    with pytest.raises(SystemExit, match="--level must be high, low or 0..1"):
        main(["clamp", model_path, "--level", "2", "--recording", easy_recording_path])
    with pytest.raises(commands.AnalysisError, match="completed episodes"):
        commands.consistency([easy_recording_path], str(tmp_path / "x"), select="all")


def test_module_entry_point():
    result = subprocess.run(
        [sys.executable, "-m", "remaster_lab.analysis", "--help"], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0
    for command in ("record", "consistency", "pca", "activity", "clamp"):
        assert command in result.stdout
