# ReMASTER hyperparameters for the RL Baselines3 Zoo (rl_zoo3), read by
#   python -m sb3_remaster.zoo train --algo remaster --env ENV_ID
# (or pass this file to the zoo with --conf-file). Keys are ReMASTER's constructor arguments plus
# the zoo's own (n_timesteps, n_envs, normalize, env_wrapper, policy_kwargs as a string, ...).
#
# PendulumNoVel-v1 and LunarLanderContinuousNoVel-v3 are tuned; the other entries are starting
# points. Everything not given is the paper's setting (critic/actor learning rates 3e-4/1e-4, 16
# windows of 25 steps, an update every 2 steps, K = 0.16, rho_max 16, OU noise 0.75 above a 0.1
# floor, neuronal noise std 0.2, MTSRNN levels (100, 50) with tau (2, 8)).
# The paper's noise schedules decay per episode at 1/3000, right for its 12,000-episode runs and
# too slow for a 100k-step gym task; here they decay per env step (noise_schedule_unit: step,
# action_noise_decay = 1 / e-folding steps): the untuned entries with an e-folding time of about a
# quarter of n_timesteps, the tuned ones with their study's.
# Tune with: benchmarks/tune_pomdp.sh ENV_ID STEPS TRIALS (the zoo's -optimize, resumable).
# The LSTM core: -params policy_kwargs:"dict(rnn_type='lstm')".
# Replay: ReMASTER's default is the authors' (episodes padded with sequence_length - 1 rows of
# capacity, the newest max_episode_steps + sequence_length rows held back, pass B from the stored
# state). The three task entries below were tuned and measured (benchmarks/results/pomdp.csv) with
# the port's replay, which they keep, so that their numbers reproduce; `default` runs ReMASTER's own.

# Any env without an entry below
default:
  n_timesteps: !!float 1e6
  policy: 'MtsrnnPolicy'
  noise_schedule_unit: step
  action_noise_decay: !!float 4e-6
  neuronal_noise_decay: !!float 4e-6

# 200 steps per episode, angular velocity masked (rl_zoo3's NoVel wrapper).
# TUNED for the MTSRNN: the best of 20 trials of the zoo's Optuna at 40k steps (trial 8, -136),
#   OMP_NUM_THREADS=1 benchmarks/tune_pomdp.sh PendulumNoVel-v1 40000 20
# (study: benchmarks/results/tuning/remaster_PendulumNoVel-v1.db). The decays are 1 / 158,597 steps
# (noise_efold_steps). Its LSTM core (benchmarks/pomdp.py's remaster-lstm) takes these values too,
# with its own policy_kwargs.
PendulumNoVel-v1:
  normalize: true
  n_timesteps: !!float 1e5
  policy: 'MtsrnnPolicy'
  replay_buffer_kwargs: {pad_episodes: false, unsampled_newest: 0}
  pass_b_from_stored_state: false
  buffer_size: 100000
  learning_rate: !!float 3.6957993604177136e-4
  actor_learning_rate: !!float 9.094941216081253e-5
  sequence_length: 50
  batch_size: 8
  rho_max: 2.0
  train_freq: 1
  discount_k: 0.037301988757234436
  action_noise_scale: 0.8527062626041171
  action_noise_floor: 0.2
  noise_schedule_unit: step
  action_noise_decay: !!float 6.305277534515236e-6
  neuronal_noise_decay: !!float 6.305277534515236e-6
  policy_kwargs: "dict(timescales=(2.0, 4.0), noise_std=0.0)"

# 999 steps per episode, sparse reward at the goal, velocity masked. Not tuned. The actor follows
# the low level's TD error, and the paper's K = 0.16 gives that level gamma 0.92 (a ~12-step
# horizon), while the goal's reward comes 100+ steps after the car starts to swing (the zoo's
# ppo_lstm entry has gamma 0.9999): K = 0.01 gives gamma (0.995, 0.99875) with tau (2, 8).
MountainCarContinuousNoVel-v0:
  normalize: true
  n_timesteps: !!float 3e5
  policy: 'MtsrnnPolicy'
  replay_buffer_kwargs: {pad_episodes: false, unsampled_newest: 0}
  pass_b_from_stored_state: false
  buffer_size: 300000
  discount_k: 0.01
  noise_schedule_unit: step
  action_noise_decay: !!float 1.3e-5
  neuronal_noise_decay: !!float 1.3e-5

# Box2D (pip install "gymnasium[box2d]"), up to 1000 steps per episode, velocities masked.
# TUNED for the MTSRNN: the best of the zoo's Optuna at 200k steps per trial (trial 0, -13.6; the
# next best -97.0). The study was warm-started with two trials, Pendulum's tuned trial with K = 0.02
# and the untuned entry (the paper's settings with K = 0.02 and per-step decays of 4e-6, -181.5):
#   python benchmarks/enqueue_trial.py LunarLanderContinuousNoVel-v3 --best-of PendulumNoVel-v1 --set discount_k=0.02
#   python benchmarks/enqueue_trial.py LunarLanderContinuousNoVel-v3 --set learning_rate=3e-4 \
#     --set actor_learning_rate=1e-4 --set sequence_length=25 --set batch_size=16 --set rho_max=16 \
#     --set train_freq=2 --set discount_k=0.02 --set action_noise_scale=0.75 --set action_noise_floor=0.1 \
#     --set noise_efold_steps=250000 --set timescales=2,8 --set noise_std=0.2
#   OMP_NUM_THREADS=1 benchmarks/tune_pomdp.sh LunarLanderContinuousNoVel-v3 200000 10
# (study: benchmarks/results/tuning/remaster_LunarLanderContinuousNoVel-v3.db). It stopped at 9 of
# those 10 (7 finished, 2 pruned; 2 more were stopped with kill -INT, FAIL, which the zoo does not
# count), so a rerun of the command adds a trial. So the entry is PendulumNoVel-v1's tuned one with
# K = 0.02: gamma 0.99 for the low level (tau 2, the gamma of the zoo's tuned SAC entry for
# LunarLanderContinuous-v3) and 0.995 for the high one (tau 4); the paper's K = 0.16 (gamma 0.92)
# would look ~12 steps ahead of a landing that takes a few hundred. The decays are 1 / 158,597
# steps (noise_efold_steps): the action noise amplitude, 0.85 exp(-steps / 158,597) + 0.2, is 0.4
# at 230k steps and 0.25 at 450k.
LunarLanderContinuousNoVel-v3:
  normalize: true
  n_timesteps: !!float 1e6
  policy: 'MtsrnnPolicy'
  replay_buffer_kwargs: {pad_episodes: false, unsampled_newest: 0}
  pass_b_from_stored_state: false
  buffer_size: 500000
  learning_rate: !!float 3.6957993604177136e-4
  actor_learning_rate: !!float 9.094941216081253e-5
  sequence_length: 50
  batch_size: 8
  rho_max: 2.0
  train_freq: 1
  discount_k: 0.02
  action_noise_scale: 0.8527062626041171
  action_noise_floor: 0.2
  noise_schedule_unit: step
  action_noise_decay: !!float 6.305277534515236e-6
  neuronal_noise_decay: !!float 6.305277534515236e-6
  policy_kwargs: "dict(timescales=(2.0, 4.0), noise_std=0.0)"
