"""What a TensorBoard user sees: the event file holds every documented key."""

import glob

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_remaster import ReMASTER

EXPECTED_KEYS = {
    "rollout/ep_rew_mean",
    "rollout/ep_len_mean",
    "rollout/success_rate",
    "train/critic_loss",
    "train/value_loss_level_1",
    "train/value_loss_level_2",
    "train/actor_loss",
    "train/rho_mean",
    "train/rho_clipped_fraction",
    "train/action_noise",
    "train/neuronal_noise",
    "train/learning_rate",
    "train/actor_learning_rate",
    "train/critic_grad_norm",
    "train/actor_grad_norm",
    "train/mean_saturation_dim_0",
    "train/mean_saturation_dim_1",
    "train/actor_target_distance",
    "rollout/actions_out_of_bounds",
    "time/fps",
}


def test_tensorboard_keys(tmp_path):
    model = ReMASTER(
        "MtsrnnPolicy",
        "SequentialTargets-v0",
        tensorboard_log=str(tmp_path),
        policy_kwargs=dict(level_sizes=(12, 6)),
        learning_starts=64,
        buffer_size=4000,
        batch_size=4,
        sequence_length=8,
        seed=0,
    )
    model.learn(total_timesteps=600, log_interval=1)  # the first episodes end by time-out at 128 steps
    (run_dir,) = glob.glob(str(tmp_path / "ReMASTER_1"))
    events = EventAccumulator(run_dir)
    events.Reload()
    assert EXPECTED_KEYS <= set(events.Tags()["scalars"])
    # each optimiser's own rate (the defaults: critic 3e-4, actor 1e-4)
    for tag, rate in (("train/learning_rate", 3e-4), ("train/actor_learning_rate", 1e-4)):
        assert {round(event.value, 10) for event in events.Scalars(tag)} == {rate}
    # n_updates goes to stdout/CSV only, as in SB3
    assert "train/n_updates" not in events.Tags()["scalars"]
    # a second learn() continues the same run with reset_num_timesteps=False
    model.learn(total_timesteps=200, reset_num_timesteps=False, log_interval=1)
    assert len(glob.glob(str(tmp_path / "ReMASTER_*"))) == 1
