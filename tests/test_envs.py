"""Tests of the SequentialTargets environment against the authors' code (spec section 1)."""

import math
import warnings

import gymnasium
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sb3_remaster  # noqa: F401  (registers the env)
from sb3_remaster.envs import ENV_ID, MAX_EPISODE_STEPS, RENDER_COLOURS, SequentialTargetsEnv, check_sequence

# Targets far from the robot's paths used below, so that nothing is scored by accident.
FAR = {"R": (14.0, 14.0), "G": (1.0, 14.0), "B": (14.0, 1.0)}
HEADLESS = "ignore:render_mode='human' with the non-interactive"


def placed(robot, targets=FAR, **kwargs):
    env = SequentialTargetsEnv(**kwargs)
    obs, info = env.reset(seed=0, options={"robot": robot, "targets": targets})
    return env, obs, info


def step(env, a1, a2):
    return env.step(np.array([a1, a2], dtype=np.float32))


# ---------------------------------------------------------------- API and checkers


@pytest.mark.filterwarnings(HEADLESS)
@pytest.mark.filterwarnings("ignore:.*Not able to test alternative render modes")
def test_gymnasium_check_env():
    from gymnasium.utils.env_checker import check_env

    check_env(gymnasium.make("SequentialTargets-v0").unwrapped)
    check_env(SequentialTargetsEnv(render_mode="rgb_array"))


def test_sb3_check_env():
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(SequentialTargetsEnv(), warn=True)
        check_env(SequentialTargetsEnv(sequence="GBR", reward_obs_index=5), warn=True)


@pytest.mark.parametrize("env_id", ["SequentialTargets-v0", "sb3_remaster:SequentialTargets-v0"])
def test_make(env_id):
    env = gymnasium.make(env_id, sequence="GBR")
    assert env.spec.max_episode_steps == MAX_EPISODE_STEPS == 128
    assert env.unwrapped.sequence == "GBR"
    obs, info = env.reset(seed=1)
    assert obs.shape == (12,) and obs.dtype == np.float32
    env.step(env.action_space.sample())


def test_spaces():
    env = SequentialTargetsEnv()
    assert env.action_space == gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
    space = env.observation_space
    assert space.dtype == np.float32 and space.shape == (12,)
    np.testing.assert_array_equal(space.low, np.array([0] * 5 + [-1] * 6 + [-0.1], dtype=np.float32))
    np.testing.assert_array_equal(space.high, np.array([1] * 11 + [5.0], dtype=np.float32))
    paper = SequentialTargetsEnv(reward_obs_index=5).observation_space
    assert paper.low[5] == np.float32(-0.1) and paper.high[5] == 5.0 and paper.low[11] == -1.0


def test_info_keys_at_reset_and_step():
    env, _, info = placed((5.0, 5.0, 1.0))
    assert info == {
        "robot_position": (5.0, 5.0),
        "heading": 1.0,
        "target_positions": FAR,
        "n_reached": 0,
        "reached": (),
        "is_success": False,
    }
    _, _, _, _, info = step(env, 0.0, 0.0)
    assert set(info) == {
        "robot_position", "heading", "target_positions", "n_reached", "reached", "is_success"
    }


def test_step_before_reset():
    with pytest.raises(gymnasium.error.ResetNeeded):
        SequentialTargetsEnv().step(np.zeros(2, dtype=np.float32))


# ---------------------------------------------------------- kinematics (the authors' code: step() and the walls)


def test_straight_move():
    env, _, _ = placed((5.0, 5.0, 0.0))
    _, reward, terminated, truncated, info = step(env, 1.0, 1.0)
    assert info["robot_position"] == pytest.approx((5.8, 5.0))
    assert info["heading"] == 0.0
    assert (reward, terminated, truncated) == (0.0, False, False)


def test_pure_turn():
    env, _, _ = placed((5.0, 5.0, 0.0))
    _, _, _, _, info = step(env, 1.0, -1.0)
    assert info["robot_position"] == (5.0, 5.0)
    assert info["heading"] == pytest.approx(2.0)
    # a1 - a2 < 0 turns clockwise; the heading wraps into [0, 2 pi).
    _, _, _, _, info = step(env, -1.0, 1.0)
    _, _, _, _, info = step(env, -1.0, 1.0)
    assert info["heading"] == pytest.approx(2 * math.pi - 2.0)


def test_translation_clipped_per_axis():
    env, _, _ = placed((5.0, 5.0, math.pi / 4))
    _, _, _, _, info = step(env, 3.0, 3.0)
    assert info["robot_position"] == pytest.approx((5.8, 5.8))
    assert info["heading"] == pytest.approx(math.pi / 4)


def test_rotation_clipped():
    env, _, _ = placed((5.0, 5.0, 0.0))
    _, _, _, _, info = step(env, 3.0, -3.0)
    assert info["heading"] == pytest.approx(math.pi)
    assert info["robot_position"] == (5.0, 5.0)


def test_translation_uses_heading_before_turn():
    env, _, _ = placed((5.0, 5.0, 0.0))
    _, _, _, _, info = step(env, 1.0, 0.5)  # forward 0.6 along x, then turn 0.5 rad
    assert info["robot_position"] == pytest.approx((5.6, 5.0))
    assert info["heading"] == pytest.approx(0.5)


def test_wall_undoes_move_keeps_turn():
    env, _, _ = placed((14.5, 5.0, 0.0))
    obs, reward, terminated, _, info = step(env, 1.0, 0.5)  # would reach x = 15.1
    assert reward == pytest.approx(-0.1)
    assert obs[11] == np.float32(-0.1)
    assert info["robot_position"] == (14.5, 5.0)
    assert info["heading"] == pytest.approx(0.5)
    assert not terminated
    obs, reward, _, _, _ = step(env, 0.0, 0.0)
    assert reward == 0.0 and obs[11] == 0.0  # one-step pulse


def test_wall_step_scores_no_target():
    # The move would end on red but also outside the field: penalty, nothing scored.
    targets = {"R": (15.0, 5.0), "G": (1.0, 14.0), "B": (14.0, 1.0)}
    env, _, _ = placed((14.5, 5.0, 0.0), targets)
    _, reward, _, _, info = step(env, 1.0, 1.0)
    assert reward == pytest.approx(-0.1) and info["n_reached"] == 0


def test_paper_kinematics():
    env, _, _ = placed((5.0, 5.0, 0.0), rotation_gain=math.pi / 4, speed=math.pi / 4, clip_actions=True)
    _, _, _, _, info = step(env, 3.0, -3.0)
    assert info["heading"] == pytest.approx(math.pi / 2)  # 90 degrees at most
    _, _, _, _, info = step(env, 5.0, 5.0)
    assert info["robot_position"] == pytest.approx((5.0, 5.0 + math.pi / 4))


def test_out_of_box_actions_accepted():
    env, _, _ = placed((5.0, 5.0, 0.0))
    _, _, _, _, info = step(env, 1e6, 1e6)
    assert info["robot_position"] == pytest.approx((5.8, 5.0))
    _, _, _, _, info = env.step([1e308, -1e308])  # a1 - a2 overflows: still a clipped turn
    assert info["heading"] == pytest.approx(math.pi)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_action_rejected_state_unchanged(bad):
    env, _, _ = placed((5.0, 5.0, 0.3))
    twin, _, _ = placed((5.0, 5.0, 0.3))
    step(env, 0.5, 0.2)
    step(twin, 0.5, 0.2)
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([bad, 0.0]))
    with pytest.raises(ValueError, match="action"):
        env.step([0.0, bad])
    a = step(env, 0.3, 0.9)
    b = step(twin, 0.3, 0.9)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1:] == b[1:]


def test_bad_action_shape():
    env, _, _ = placed((5.0, 5.0, 0.0))
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="action"):
        env.step("ab")
    # A (1, 2) batch of one is accepted.
    env.step(np.ones((1, 2), dtype=np.float32))


# ---------------------------------------------------------- reward and termination (the authors' code: reward_fun())

# Straight-line scene along y = 5: the robot passes the targets at x = 5.8, 6.6, 7.4.
LINE = {"R": (5.85, 5.0), "G": (6.6, 5.2), "B": (7.4, 4.9)}


def test_rewards_in_sequence_order():
    env, _, _ = placed((5.0, 5.0, 0.0), LINE)
    obs, reward, terminated, _, info = step(env, 1.0, 1.0)
    assert reward == pytest.approx(0.8 / 1.05)
    assert obs[11] == pytest.approx(0.8 / 1.05)
    assert (terminated, info["n_reached"], info["reached"], info["is_success"]) == (False, 1, ("R",), False)
    _, reward, terminated, _, info = step(env, 1.0, 1.0)
    assert reward == pytest.approx(2.0 / 1.2)
    assert (terminated, info["reached"]) == (False, ("R", "G"))
    obs, reward, terminated, truncated, info = step(env, 1.0, 1.0)
    assert reward == pytest.approx(5.0 / 1.1)  # distance to the third target, not green
    assert obs[11] == pytest.approx(5.0 / 1.1)
    assert (terminated, truncated, info["n_reached"], info["is_success"]) == (True, False, 3, True)


def test_sequence_gbr_pays_green_first():
    # Same line, colours reordered so that G, B, R are met in turn.
    targets = {"G": LINE["R"], "B": LINE["G"], "R": LINE["B"]}
    env, _, _ = placed((5.0, 5.0, 0.0), targets, sequence="GBR")
    rewards = [step(env, 1.0, 1.0)[1] for _ in range(3)]
    assert rewards == pytest.approx([0.8 / 1.05, 2.0 / 1.2, 5.0 / 1.1])
    assert env.step([0.0, 0.0])[2]  # terminated stays True after completion


def test_single_target_sequence():
    env, _, _ = placed((5.0, 5.0, 0.0), LINE, sequence="R")
    _, reward, terminated, _, info = step(env, 1.0, 1.0)
    assert reward == pytest.approx(0.8 / 1.05)
    assert terminated and info["is_success"] and info["reached"] == ("R",)


def test_partial_sequence_ignores_other_targets():
    env, _, _ = placed((5.0, 5.0, 0.0), LINE, sequence="RB")
    rewards = [step(env, 1.0, 1.0)[1:3] for _ in range(3)]
    assert rewards[0][0] == pytest.approx(0.8 / 1.05)
    assert rewards[1] == (0.0, False)  # green is not in the sequence
    assert rewards[2][0] == pytest.approx(2.0 / 1.1) and rewards[2][1]


def test_out_of_order_pays_nothing_and_counts_nothing():
    targets = {"G": (5.8, 5.0), "R": (6.6, 5.0), "B": (14.0, 1.0)}
    env, _, _ = placed((5.0, 5.0, 0.0), targets)
    _, reward, _, _, info = step(env, 1.0, 1.0)  # on green first
    assert reward == 0.0 and info["n_reached"] == 0
    _, reward, _, _, info = step(env, 1.0, 1.0)  # red
    assert reward == pytest.approx(0.8) and info["n_reached"] == 1
    _, reward, _, _, info = step(env, -1.0, -1.0)  # back onto green, now in order
    assert reward == pytest.approx(2.0) and info["reached"] == ("R", "G")


def test_target_pays_once():
    env, _, _ = placed((5.0, 5.0, 0.0), LINE)
    assert step(env, 1.0, 1.0)[1] > 0
    assert step(env, 0.0, 0.0)[1] == 0.0  # still on red
    step(env, -1.0, -1.0)
    assert step(env, 1.0, 1.0)[1] == 0.0  # back on red


def test_contact_is_strict():
    targets = {"R": (5.0 + 0.8 + 0.4, 5.0), "G": (1.0, 14.0), "B": (14.0, 1.0)}
    env, _, _ = placed((5.0, 5.0, 0.0), targets)
    assert step(env, 1.0, 1.0)[1] == 0.0  # exactly at 0.4 (up to rounding): not reached
    env, _, _ = placed((5.0, 5.0, 0.0), {**targets, "R": (6.19, 5.0)})
    assert step(env, 1.0, 1.0)[1] == pytest.approx(0.8 / 1.39)


def test_reward_scales_argument():
    env, _, _ = placed((5.0, 5.0, 0.0), LINE, sequence="R", reward_scales=(3.0,))
    assert step(env, 1.0, 1.0)[1] == pytest.approx(3.0 / 1.05)


def run_to_completion(env, idle_steps):
    for _ in range(idle_steps):
        assert not step(env, 0.0, 0.0)[2]
    for _ in range(3):
        out = step(env, 1.0, 1.0)
    return out


def test_success_within_50_steps():
    env, _, _ = placed((5.0, 5.0, 0.0), LINE)
    _, _, terminated, _, info = run_to_completion(env, 47)  # completed at step 50
    assert terminated and info["is_success"]


def test_no_success_after_50_steps():
    env, _, _ = placed((5.0, 5.0, 0.0), LINE)
    _, _, terminated, _, info = run_to_completion(env, 48)  # completed at step 51
    assert terminated and not info["is_success"]
    env, _, _ = placed((5.0, 5.0, 0.0), LINE, success_steps=51)
    assert run_to_completion(env, 48)[4]["is_success"]


def test_truncation_by_registered_time_limit():
    env = gymnasium.make("SequentialTargets-v0")
    env.reset(seed=0, options={"robot": (5.0, 5.0, 0.0), "targets": FAR})
    for t in range(1, MAX_EPISODE_STEPS + 1):
        _, _, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
        assert not terminated
        assert truncated == (t == MAX_EPISODE_STEPS)
        assert info["is_success"] is False


def test_raw_env_never_truncates():
    env, _, _ = placed((5.0, 5.0, 0.0))
    for _ in range(300):
        assert step(env, 0.0, 0.0)[2:4] == (False, False)


# ---------------------------------------------------------- observation (the authors' code: get_obs())


def expected_obs(x, y, heading, targets, reward, scale=3.0):
    values = []
    for c in "RGB":
        values.append(math.exp(-math.dist((x, y), targets[c]) / scale))
    c, s = math.cos(heading), math.sin(heading)
    front = min((15 - x) / c if c > 0 else x / -c, (15 - y) / s if s > 0 else y / -s)
    back = min(x / c if c > 0 else (15 - x) / -c, y / s if s > 0 else (15 - y) / -s)
    values += [math.exp(-front / scale), math.exp(-back / scale)]
    for col in "RGB":
        tx, ty = targets[col]
        t = math.atan2(ty - y, tx - x) - heading
        values += [math.sin(t), math.cos(t)]
    return np.array(values + [reward])


def test_observation_hand_checked():
    targets = {"R": (6.0, 8.0), "G": (3.0, 10.0), "B": (1.0, 4.0)}
    heading = math.pi / 6
    _, obs, _ = placed((3.0, 4.0, heading), targets)
    # Distances 5, 6, 2; front wall along the heading is x = 15 at 12 / cos 30; back is x = 0.
    by_hand = [
        math.exp(-5 / 3),
        math.exp(-6 / 3),
        math.exp(-2 / 3),
        math.exp(-(12 / math.cos(heading)) / 3),
        math.exp(-(3 / math.cos(heading)) / 3),
        math.sin(math.atan2(4, 3) - heading),
        math.cos(math.atan2(4, 3) - heading),
        math.sin(math.pi / 2 - heading),
        math.cos(math.pi / 2 - heading),
        math.sin(math.pi - heading),
        math.cos(math.pi - heading),
        0.0,
    ]
    np.testing.assert_allclose(obs, by_hand, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(obs, expected_obs(3.0, 4.0, heading, targets, 0.0), rtol=1e-6, atol=1e-7)


def test_observation_after_moves():
    targets = {"R": (6.0, 8.0), "G": (3.0, 10.0), "B": (1.0, 4.0)}
    env, _, _ = placed((3.0, 4.0, 2.5), targets)
    for a in [(0.4, 0.9), (1.0, -0.3), (-0.5, -0.8)]:
        obs, reward, _, _, info = step(env, *a)
        x, y = info["robot_position"]
        expected = expected_obs(x, y, info["heading"], targets, reward)
        np.testing.assert_allclose(obs, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "heading, front, back",
    [(0.0, 15 - 3.0, 3.0), (math.pi / 2, 15 - 4.0, 4.0), (math.pi, 3.0, 12.0), (3 * math.pi / 2, 4.0, 11.0)],
)
def test_wall_distances_axis_aligned(heading, front, back):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no division-by-zero warnings
        _, obs, _ = placed((3.0, 4.0, heading))
    assert obs[3] == pytest.approx(math.exp(-front / 3), rel=1e-6)
    assert obs[4] == pytest.approx(math.exp(-back / 3), rel=1e-6)


def test_on_target_bearing():
    # atan2(0, 0) = 0 in the original, so the bearing is -heading.
    _, obs, _ = placed((8.0, 8.0, 1.0), {"R": (8.0, 8.0), "G": (1.0, 14.0), "B": (14.0, 1.0)})
    assert obs[0] == 1.0
    assert obs[5:7] == pytest.approx([math.sin(-1.0), math.cos(-1.0)], abs=1e-7)


def test_paper_observation_layout_and_scale():
    targets = {"R": (6.0, 8.0), "G": (3.0, 10.0), "B": (1.0, 4.0)}
    env, code_obs, _ = placed((3.0, 4.0, 0.7), targets)
    paper_env, paper_obs, _ = placed((3.0, 4.0, 0.7), targets, reward_obs_index=5, obs_scale=5.0)
    assert paper_obs[0] == pytest.approx(math.exp(-5 / 5))
    np.testing.assert_array_equal(paper_obs[6:], code_obs[5:11])
    env, _, _ = placed((14.5, 5.0, 0.0), reward_obs_index=5)
    assert step(env, 1.0, 1.0)[0][5] == np.float32(-0.1)


# ---------------------------------------------------------------- reset: placement, options, seeding


def test_sampled_placement_follows_the_code():
    env = SequentialTargetsEnv()
    for seed in range(300):
        _, info = env.reset(seed=seed)
        x, y = info["robot_position"]
        assert 0 <= x <= 15 and 0 <= y <= 15 and 0 <= info["heading"] < 2 * math.pi
        pts = list(info["target_positions"].values())
        assert all(5.5 <= v <= 9.5 for p in pts for v in p)
        assert all(math.dist(p, q) > math.sqrt(2) for i, p in enumerate(pts) for q in pts[i + 1 :])


def test_sampled_placement_paper_values():
    env = SequentialTargetsEnv(target_area=8.0, min_target_distance=2.0)
    seen = []
    for seed in range(300):
        pts = list(env.reset(seed=seed)[1]["target_positions"].values())
        assert all(3.5 <= v <= 11.5 for p in pts for v in p)
        assert all(math.dist(p, q) > 2.0 for i, p in enumerate(pts) for q in pts[i + 1 :])
        seen += [v for p in pts for v in p]
    assert min(seen) < 4.0 and max(seen) > 11.0  # beyond the code's 4 x 4 square


def test_robot_start_covers_field():
    env = SequentialTargetsEnv()
    xs = [env.reset(seed=s)[1]["robot_position"][0] for s in range(300)]
    assert min(xs) < 1.0 and max(xs) > 14.0


def test_seeding_and_no_global_rng():
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    env = SequentialTargetsEnv()
    a = env.reset(seed=7)
    b = env.reset(seed=7)
    c = env.reset()
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1] and a[1] != c[1]
    np.testing.assert_array_equal(np.random.get_state()[1], before)


def test_reset_options_partial():
    env = SequentialTargetsEnv()
    _, info = env.reset(seed=3, options={"robot": (1.0, 2.0, -math.pi / 2)})
    assert info["robot_position"] == (1.0, 2.0)
    assert info["heading"] == pytest.approx(3 * math.pi / 2)
    assert all(5.5 <= v <= 9.5 for p in info["target_positions"].values() for v in p)
    _, info = env.reset(seed=3, options={"targets": FAR})
    assert info["target_positions"] == FAR
    _, info = env.reset(seed=3, options={"robot": (0.0, 15.0, 7.0)})
    assert info["heading"] == pytest.approx(7.0 - 2 * math.pi)
    env.reset(options={})


@pytest.mark.parametrize(
    "options, match",
    [
        ({"robt": (1, 1, 0)}, "robt"),
        ({"robot": (1.0, 1.0)}, "robot"),
        ({"robot": (16.0, 1.0, 0.0)}, "robot"),
        ({"robot": (1.0, -0.1, 0.0)}, "robot"),
        ({"robot": (1.0, 1.0, math.nan)}, "robot"),
        ({"robot": "abc"}, "robot"),
        ({"targets": {"R": (1, 1), "G": (2, 2)}}, "targets"),
        ({"targets": {"R": (1, 1), "G": (2, 2), "B": (3, 3), "Y": (4, 4)}}, "targets"),
        ({"targets": {"R": (1, 1), "G": (2, 2), "B": (3,)}}, "targets"),
        ({"targets": {"R": (1, 1), "G": (2, 20), "B": (3, 3)}}, "targets"),
        ({"targets": {"R": (1, 1), "G": (2, "x"), "B": (3, 3)}}, "targets"),
        ({"targets": [(1, 1), (2, 2), (3, 3)]}, "targets"),
        ([1, 2], "options"),
    ],
)
def test_bad_reset_options(options, match):
    with pytest.raises(ValueError, match=match):
        SequentialTargetsEnv().reset(seed=0, options=options)


@pytest.mark.parametrize("sequence", ["RGB", "GBR", "BGR", "R", "G", "RG", "BR", "GB"])
def test_good_sequences(sequence):
    assert SequentialTargetsEnv(sequence=sequence).sequence == sequence


@pytest.mark.parametrize("sequence", ["", "RR", "RGBR", "RGX", "rgb", "Y", 3, None, ["R", "G"]])
def test_bad_sequence(sequence):
    with pytest.raises(ValueError, match=r"sequence.*'RGB'"):
        SequentialTargetsEnv(sequence=sequence)


def test_sequence_check_is_public_and_shared_with_the_protocol():
    from remaster_lab.experiments import protocol

    assert check_sequence("GBR") == "GBR"
    with pytest.raises(ValueError, match=r"^order of the day must be .*'RGB'.*got 'RGX'"):
        check_sequence("RGX", "order of the day")
    assert protocol.check_sequence is check_sequence  # one validation of a target order
    with pytest.raises(ValueError, match="the sequence of phase 2"):
        protocol.make_protocol([10, 10], sequences=["RGB", "RGBR"])


def test_env_id_geometry_and_colours():
    env = gymnasium.make(ENV_ID, target_radius=1.5, field_size=20.0)
    assert env.unwrapped.target_radius == 1.5 and env.unwrapped.field_size == 20.0
    default = SequentialTargetsEnv()
    assert (default.field_size, default.target_radius) == (15.0, 0.4)
    with pytest.raises(AttributeError):
        default.target_radius = 1.0  # read-only
    env.close()
    # The rendered targets have the one definition of the colours
    targets = {"R": (6.0, 6.0), "G": (9.0, 6.0), "B": (7.5, 9.0)}
    rendering = SequentialTargetsEnv(render_mode="rgb_array")
    rendering.reset(options={"robot": (1.0, 1.0, 0.0), "targets": targets})
    image = rendering.render()
    scale = rendering.render_size / rendering.field_size
    for colour, (x, y) in targets.items():
        assert tuple(image[int((rendering.field_size - y) * scale), int(x * scale)]) == RENDER_COLOURS[colour]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"obs_scale": 0.0}, "obs_scale"),
        ({"target_area": 20.0}, "target_area"),
        ({"min_target_distance": 4.0}, "min_target_distance"),
        ({"reward_obs_index": 12}, "reward_obs_index"),
        ({"reward_obs_index": 2.0}, "reward_obs_index"),
        ({"reward_scales": (1.0, 2.0)}, "reward_scales"),
        ({"reward_scales": 1.0}, "reward_scales"),
        ({"success_steps": 0}, "success_steps"),
        ({"max_turn": -1.0}, "max_turn"),
        ({"render_mode": "ansi"}, "render_mode"),
        ({"speed": math.nan}, "speed"),
    ],
)
def test_bad_constructor_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SequentialTargetsEnv(**kwargs)


def test_targets_far_apart_are_placed_even_where_red_leaves_no_room():
    # At d > area / sqrt(2), a red near the centre leaves no room for green: the placement starts over
    env = SequentialTargetsEnv(target_area=4.0, min_target_distance=3.9)
    for seed in range(5):
        _, info = env.reset(seed=seed)
        points = np.array(list(info["target_positions"].values()))
        distances = np.linalg.norm(points[:, None] - points[None], axis=-1)[np.triu_indices(3, 1)]
        assert np.all(distances > 3.9)


# ---------------------------------------------------------------- property-based

coordinate = st.floats(0.0, 15.0, allow_nan=False)
point = st.tuples(coordinate, coordinate)
scene = st.fixed_dictionaries(
    {
        "robot": st.tuples(coordinate, coordinate, st.floats(-1e3, 1e3, allow_nan=False)),
        "targets": st.fixed_dictionaries({"R": point, "G": point, "B": point}),
    }
)
huge = st.floats(-1e6, 1e6, allow_nan=False)
actions = st.lists(st.tuples(huge, huge), min_size=1, max_size=30)


@settings(max_examples=150, deadline=None)
@given(scene=scene, actions=actions, sequence=st.sampled_from(["RGB", "GBR", "BGR", "R", "BG"]))
def test_observations_stay_in_space(scene, actions, sequence):
    env = SequentialTargetsEnv(sequence=sequence)
    obs, _ = env.reset(seed=0, options=scene)
    assert env.observation_space.contains(obs)
    for a in actions:
        obs, reward, terminated, _, info = env.step(np.array(a, dtype=np.float32))
        assert np.all(np.isfinite(obs)) and env.observation_space.contains(obs), obs
        assert math.isfinite(reward)
        x, y = info["robot_position"]
        assert 0 <= x <= 15 and 0 <= y <= 15 and 0 <= info["heading"] < 2 * math.pi
        if terminated:
            break


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), actions=actions)
def test_same_seed_same_episode(seed, actions):
    runs = []
    for _ in range(2):
        env = SequentialTargetsEnv()
        obs, _ = env.reset(seed=seed)
        trace = [obs]
        for a in actions:
            obs, reward, terminated, _, _ = env.step(np.array(a, dtype=np.float32))
            trace.append(obs)
            if terminated:
                obs, _ = env.reset()
                trace.append(obs)
        runs.append(np.array(trace))
    np.testing.assert_array_equal(runs[0], runs[1])


# ---------------------------------------------------------------- rendering


def test_render_rgb_array():
    targets = {"R": (5.8, 5.0), "G": (10.0, 10.0), "B": (3.0, 12.0)}
    env, _, _ = placed((5.0, 5.0, 0.0), targets, render_mode="rgb_array")
    frame = env.render()
    size = env.render_size
    assert frame.shape == (size, size, 3) and frame.dtype == np.uint8
    px = size / 15

    def pixel(x, y):
        return tuple(frame[int((15 - y) * px), int(x * px)])

    assert pixel(10.0, 10.0) == (30, 160, 60)
    assert pixel(3.0, 12.0) == (40, 80, 220)
    assert pixel(5.8, 5.0) == (220, 40, 40)
    assert pixel(5.0, 5.0) == (30, 30, 30)  # robot
    step(env, 1.0, 1.0)  # reach red: drawn as a ring now
    step(env, 0.0, 1.0)
    step(env, 1.0, 1.0)
    frame = env.render()
    assert pixel(5.8, 5.0 + 0.35) == (220, 40, 40)
    assert (frame[:, :, 0] == 150).sum() > 20  # trail


def test_render_without_mode_returns_none():
    env, _, _ = placed((5.0, 5.0, 0.0))
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None


def test_render_human_headless():
    import matplotlib

    matplotlib.use("Agg")
    env = SequentialTargetsEnv(render_mode="human")
    with pytest.warns(UserWarning, match="non-interactive"):
        env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once only
        env.step(np.zeros(2, dtype=np.float32))
        assert env.render() is None
    env.close()


def test_record_video(tmp_path):
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    env = gymnasium.make("SequentialTargets-v0", render_mode="rgb_array", max_episode_steps=20)
    folder = tmp_path / "videos"
    env = RecordVideo(env, video_folder=str(folder), episode_trigger=lambda _: True, disable_logger=True)
    env.reset(seed=0)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        done = terminated or truncated
    env.close()
    videos = list(folder.glob("*.mp4"))
    assert videos and videos[0].stat().st_size > 0
