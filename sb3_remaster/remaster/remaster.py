"""ReMASTER: Recurrent Multi-timescale Actor-critic with STochastic Experience Replay (Han, Doya & Tani)."""

import math
from collections.abc import Sequence
from copy import deepcopy
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, ConvertCallback, ProgressBarCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import FloatSchedule, polyak_update, update_learning_rate

try:
    from tqdm.rich import tqdm
except ImportError:  # tqdm and rich come with the `extra` extra, as in SB3 (its progress bar says so)
    tqdm = None

from sb3_remaster.common.backends import state_arrays
from sb3_remaster.common.buffers import SequenceReplayBuffer
from sb3_remaster.common.fused_update import (
    FusedUpdate,
    fill_fused_config,
    fused_config_size,
    fused_stats,
    fused_stats_size,
    fused_update_unavailable,
)
from sb3_remaster.common.noise import AnnealedOUNoise
from sb3_remaster.common.type_aliases import (
    ActingInputs,
    ReplayOutputs,
    RNNState,
    SequenceReplayBufferSamples,
    TrainingTargets,
    UpdateStats,
)
from sb3_remaster.remaster import update
from sb3_remaster.remaster.policies import MtsrnnPolicy, ReMASTERPolicy
from sb3_remaster.remaster.schedules import NoiseSchedules
from sb3_remaster.remaster.snapshot import CollectionState

SelfReMASTER = TypeVar("SelfReMASTER", bound="ReMASTER")

#: Episodes of the paper's phase 1, the budget of ``learn()`` when none is given.
PAPER_PHASE1_EPISODES = 12_000


class NonFiniteLossError(ValueError):
    """An update's loss is not finite; the weights are left as they were. A ``ValueError``, as
    torch's distributions raise for NaN parameters, so that rl-zoo3's Optuna objective prunes such
    a trial (it prunes on ``ValueError`` and ``AssertionError``) instead of ending the study."""


class EpisodeProgressBar(ProgressBarCallback):
    """SB3's progress bar, counting episodes instead of steps (for episode budgets)."""

    def __init__(self, max_episodes: int) -> None:
        super().__init__()
        self.max_episodes = max_episodes

    def _on_training_start(self) -> None:
        self.pbar = tqdm(total=self.max_episodes, desc="episodes")

    def _on_step(self) -> bool:
        self.pbar.update(int(np.sum(self.locals["dones"])))
        return True


class ReMASTER(NoiseSchedules, CollectionState, OffPolicyAlgorithm):
    """
    ReMASTER (Han, Doya & Tani): an off-policy advantage actor-critic for recurrent policies. Each
    level of the multiple-timescale RNN has its own critic with discount ``gamma_l = 1 - K / tau_l``;
    the actor follows ``rho * delta_1 * grad log pi`` with the importance ratio ``rho`` of the
    current over the stored behaviour policy, truncated at ``rho_max``; the higher critics are
    auxiliary losses that shape the shared network. Updates replay windows of stored steps from
    the stored recurrent state with fresh neuronal noise ("stochastic experience replay"), with
    truncated BPTT inside each window.

    Defaults are the paper's settings as the authors' public code (oist-cnru/ReMASTER) runs them.
    Exploration is built in: annealed OU action noise and annealed neuronal noise, both per episode
    by default (``noise_schedule_unit`` and schedules of the progress fit them to other tasks).
    Executed actions are the policy mean plus that noise and are **not** clipped to the action
    bounds (as in the original); wrap the env in ``gymnasium.wrappers.ClipAction`` if it needs them
    inside. During the warm-up the agent acts with its policy and noise (not uniformly at random)
    and only collects.

    :param policy: The policy model to use ("MtsrnnPolicy"; ``policy_kwargs=dict(rnn_type="lstm")``
        for the LSTM baseline).
    :param env: The environment to learn from (if registered in Gym, can be str).
    :param learning_rate: Learning rate of the critic loss's optimiser (paper: 3e-4); a schedule
        of the remaining progress also works.
    :param actor_learning_rate: Learning rate of the actor loss's optimiser (paper: 1e-4).
    :param buffer_size: Size of the replay buffer in steps (over all envs).
    :param learning_starts: Steps of collection without training at the start of learning and of
        every phase (``restart_schedules``), 2560 as the original. Updates also wait until the
        buffer holds a row older than the newest ones it holds back (``unsampled_newest``).
    :param batch_size: Number of **sequences** per update (paper: 16).
    :param sequence_length: Length of every sequence, the truncated-BPTT window (paper: 25).
    :param train_freq: Update the model every ``train_freq`` steps (paper: 2).
    :param gradient_steps: Gradient steps after each rollout of ``train_freq`` steps.
    :param discount_k: K of the per-level discounts ``gamma_l = 1 - K / tau_l`` (paper: 0.16).
    :param gamma: Overrides the discounts: one value for every level or one per level. ``None``
        derives them from the policy's timescales with ``discount_k``.
    :param rho_max: Truncation of the importance ratio (16 in the original code; the paper's text
        has no truncation, ``math.inf``).
    :param max_grad_norm: Clip the gradient of each loss (critic, actor) to this global norm before
        its optimiser step. ``math.inf`` (default, as the original and the paper) clips nothing. Not in
        the paper: an optional guard against outsized updates, not yet shown to prevent collapses
        (``docs/results.md``, ``examples/collapse_counterfactual.py``).
    :param actor_target_clip: Clip the actor's regression targets for the policy mean (in the
        tanh space of ``[-1, 1]``, before the loss) to ``+-actor_target_clip``. ``math.inf``
        (default, as the original and the paper) clips nothing; 1.0 keeps them inside the action
        range, which the tanh mean can approach but never reach. Not in the paper.
    :param target_tau: Polyak coefficient of a target network for the two target passes (SB3's
        ``tau`` convention: ``target = tau * online + (1 - tau) * target`` after every gradient
        step). 1.0 (default, as the original and the paper) uses the network being trained; e.g.
        0.005 keeps a slowly following copy. Not in the paper.
    :param pass_b_from_stored_state: Start the target pass B, as the authors' code, from the stored
        (stale) state after each window's first step, except in windows at an episode start shorter
        than ``sequence_length`` (True, default); False recomputes that first step with the current
        weights. With the buffer's defaults (``pad_episodes`` and ``unsampled_newest``) the replay is
        the authors' exactly; ``replay_buffer_kwargs=dict(pad_episodes=False, unsampled_newest=0),
        pass_b_from_stored_state=False`` is the port's replay (capacity counts real transitions,
        every row sampled), which collapsed on 3 of 6 phase-1 seeds against the authors' 0 of 6.
    :param fused_update: Run each update as one compiled call (``common.fused_update``): either
        core on the CPU kernels with ``fast_backward``, its parameters in one dtype (float32 or
        float64, the target network's too), its heads trained, and the RMSpropTF optimisers over
        the trained parameters in one group each (with their own steps, no step hooks), where no
        piece it computes in one call is overridden (``_on_gradient_step``, ``targets_from_replay``,
        the policy's ``replay``, ``training_pass``, ``heads``, ``training_gradients``,
        ``gradients_from_heads``); ``common.fused_update.fused_update_unavailable`` names what is
        missing. ``None`` (default): wherever it can run; ``True``: an error says why where it
        cannot; ``False``: never. The same update, term by term, but its neuronal noise comes from
        its own generator: a seeded MTSRNN run with noise differs from one with ``False`` (and the
        float rounding of any fused run differs a little). A model saved before this option existed
        loads with ``None``, so it resumes on the fused update (on its noise stream).
    :param single_value: The paper's "single V" variant: only the lowest level's critic learns from
        TD errors; the others regress on their own output of another noise draw, as the original
        (the authors' code's ``--singlev``).
    :param critic_loss_scale: Multiplies the critic loss (beta_v = 1.5 in the original; with RMSProp
        it matters only while the mean square is near its initial 1).
    :param actor_loss_scale: Multiplies the actor loss (beta_a = 0.5 in the original).
    :param action_noise_scale: Initial amplitude of the OU action noise above its floor (paper: 0.75).
    :param action_noise_floor: Amplitude the action noise decays to (paper: 0.1).
    :param action_noise_decay: Decay of the action noise, e = scale * exp(-decay * n) + floor, with
        n the episodes (or env steps, ``noise_schedule_unit``) since the schedules (re)started (paper:
        1/3000 per episode in phase 1, 1/750 when relearning). Or an SB3-style schedule: a callable
        of the remaining progress (1 at the start of ``learn``, 0 at its end) that returns the
        decay factor itself, e = scale * decay(progress_remaining) + floor (e.g. ``lambda p: p``
        anneals linearly to the floor); it must return a finite value >= 0.
    :param ou_theta: Mean reversion of the OU process (paper: 0.3).
    :param ou_clip: The OU noise is clipped at this many amplitudes (original: 3).
    :param behaviour_std_eps: Added to the amplitude where it serves as the Gaussian std of the
        behaviour and current policies in the importance ratio (original: 1e-3).
    :param neuronal_noise_decay: Decay of the neuronal noise, std = noise_std * exp(-decay * n), no
        floor, n counted as for the action noise (paper: 1/3000 per episode, then 1/750). Or a
        schedule of the remaining progress returning the factor on ``noise_std`` (finite, >= 0).
    :param noise_schedule_unit: What n counts in the exponential decays: ``"episode"`` (default,
        the paper's: episodes finished, summed over envs) or ``"step"`` (env steps, summed over
        envs, e.g. ``action_noise_decay=1 / 20_000`` for a task of a few 100k steps). Both count
        from the start of ``learn`` (``reset_num_timesteps=True``) or ``restart_schedules``. Not
        used by a decay given as a schedule of the progress.
    :param replay_buffer_kwargs: Keyword arguments of ``SequenceReplayBuffer``. Its defaults are the
        authors' replay: with one env, every finished episode of T steps takes T + ``sequence_length``
        - 1 rows of ``buffer_size`` (``pad_episodes``), and the newest ``max_episode_steps +
        sequence_length`` rows (of the env's time limit; none without one) are not sampled
        (``unsampled_newest``). With several envs nothing is padded.
    :param policy_kwargs: Arguments of the policy (``rnn_type``, ``level_sizes``, ``timescales``,
        ``noise_std``, ...), see ``ReMASTERPolicy``.
    :param stats_window_size: Window size for the rollout logging, specifying the number of episodes to average
        the reported success rate, mean episode length, and mean reward over
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param verbose: Verbosity level: 0 for no output, 1 for info messages (such as device or wrappers used), 2 for
        debug messages
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
        Setting it to auto, the code will be run on the GPU if possible.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MtsrnnPolicy": MtsrnnPolicy}
    policy: ReMASTERPolicy
    replay_buffer: SequenceReplayBuffer

    def __init__(
        self,
        policy: str | type[ReMASTERPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        actor_learning_rate: float | Schedule = 1e-4,
        buffer_size: int = 500_000,
        learning_starts: int = 2560,
        batch_size: int = 16,
        sequence_length: int = 25,
        train_freq: int | tuple[int, str] = 2,
        gradient_steps: int = 1,
        discount_k: float = 0.16,
        gamma: float | Sequence[float] | None = None,
        rho_max: float = 16.0,
        max_grad_norm: float = math.inf,
        actor_target_clip: float = math.inf,
        target_tau: float = 1.0,
        pass_b_from_stored_state: bool = True,
        fused_update: bool | None = None,
        single_value: bool = False,
        critic_loss_scale: float = 1.5,
        actor_loss_scale: float = 0.5,
        action_noise_scale: float = 0.75,
        action_noise_floor: float = 0.1,
        action_noise_decay: float | Schedule = 1.0 / 3000,
        ou_theta: float = 0.3,
        ou_clip: float = 3.0,
        behaviour_std_eps: float = 1e-3,
        neuronal_noise_decay: float | Schedule = 1.0 / 3000,
        noise_schedule_unit: str = "episode",
        replay_buffer_kwargs: dict[str, Any] | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            replay_buffer_class=SequenceReplayBuffer,
            replay_buffer_kwargs=replay_buffer_kwargs,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            support_multi_env=True,
            supported_action_spaces=None,  # checked below, with a ValueError instead of SB3's assert
        )
        action_space = getattr(self, "action_space", None)  # unset when loading without an env
        if action_space is not None and not isinstance(action_space, spaces.Box):
            raise ValueError(f"ReMASTER needs a Box action space (continuous actions), got {action_space}")
        self.gamma = gamma  # type: ignore[assignment]  # per level, resolved in _setup_model
        self.actor_learning_rate = actor_learning_rate
        self.sequence_length = sequence_length
        self.discount_k = discount_k
        self.rho_max = rho_max
        self.max_grad_norm = max_grad_norm
        self.actor_target_clip = actor_target_clip
        self.target_tau = target_tau
        self.pass_b_from_stored_state = pass_b_from_stored_state
        self.fused_update = fused_update
        self.single_value = single_value
        self.critic_loss_scale = critic_loss_scale
        self.actor_loss_scale = actor_loss_scale
        self.action_noise_scale = action_noise_scale
        self.action_noise_floor = action_noise_floor
        self.action_noise_decay = action_noise_decay
        self.ou_theta = ou_theta
        self.ou_clip = ou_clip
        self.behaviour_std_eps = behaviour_std_eps
        self.neuronal_noise_decay = neuronal_noise_decay
        self.noise_schedule_unit = noise_schedule_unit
        # Where the noise schedules and the warm-up of the current phase began (restart_schedules)
        self._schedule_start_episode = 0
        self._warmup_start_timestep = 0
        self._n_updates = 0
        self._fused_config: np.ndarray | None = None
        if _init_setup_model:
            self._setup_model()

    def _get_policy_from_name(self, policy_name: str) -> type[BasePolicy]:
        # SB3's own message names neither the choices nor where the LSTM core is chosen
        if policy_name not in self.policy_aliases:
            raise ValueError(
                f"policy must be one of {', '.join(map(repr, self.policy_aliases))} or a ReMASTERPolicy subclass, "
                f"got {policy_name!r} (the LSTM core is MtsrnnPolicy with policy_kwargs=dict(rnn_type='lstm'))"
            )
        return self.policy_aliases[policy_name]

    def _check_arguments(self) -> None:
        def positive_int(name: str, value: Any) -> None:
            if not (isinstance(value, (int, np.integer)) and value >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")

        positive_int("buffer_size", self.buffer_size)
        positive_int("batch_size", self.batch_size)
        positive_int("sequence_length", self.sequence_length)
        for name in ("learning_rate", "actor_learning_rate"):
            rate = getattr(self, name)
            number = isinstance(rate, (int, float, np.number)) and not isinstance(rate, bool)
            if not (callable(rate) or (number and 0 <= rate < math.inf)):
                raise ValueError(
                    f"{name} must be a finite number >= 0 or a schedule (a callable of the remaining progress), "
                    f"got {rate!r}"
                )
            if number:
                setattr(self, name, float(rate))  # SB3's FloatSchedule takes a Python float, not a numpy one
        frequency = self.train_freq[0] if isinstance(self.train_freq, tuple) else self.train_freq  # int or TrainFreq
        if not (isinstance(frequency, (int, np.integer)) and frequency >= 1):
            raise ValueError(f"train_freq must be an integer >= 1 or (integer >= 1, unit), got {self.train_freq!r}")
        steps = self.gradient_steps
        if not (isinstance(steps, (int, np.integer)) and not isinstance(steps, bool) and steps >= -1):
            raise ValueError(f"gradient_steps must be an integer >= 0, or -1 (one per env step), got {steps!r}")
        for name in ("critic_loss_scale", "actor_loss_scale"):
            scale = getattr(self, name)
            if not (isinstance(scale, (int, float, np.number)) and 0.0 <= scale < math.inf):
                raise ValueError(f"{name} must be a finite number >= 0 (a negative one would ascend), got {scale!r}")
        for name in ("pass_b_from_stored_state", "single_value"):  # a string such as "False" would count as True
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
            setattr(self, name, bool(getattr(self, name)))
        if not (isinstance(self.learning_starts, (int, np.integer)) and self.learning_starts >= 0):
            raise ValueError(f"learning_starts must be an integer >= 0, got {self.learning_starts!r}")
        if not self.rho_max >= 1.0:
            raise ValueError(f"rho_max must be >= 1 (math.inf for no truncation), got {self.rho_max}")
        if not (isinstance(self.max_grad_norm, (int, float)) and self.max_grad_norm > 0.0):
            raise ValueError(f"max_grad_norm must be > 0 (math.inf for no clipping), got {self.max_grad_norm}")
        if not (isinstance(self.actor_target_clip, (int, float)) and self.actor_target_clip > 0.0):
            raise ValueError(
                f"actor_target_clip must be > 0 (math.inf for no clipping), got {self.actor_target_clip}"
            )
        if not (isinstance(self.target_tau, (int, float)) and 0.0 < self.target_tau <= 1.0):
            raise ValueError(f"target_tau must be in (0, 1] (1.0: no target network), got {self.target_tau}")
        self._check_noise_schedules()
        if not (self.fused_update is None or isinstance(self.fused_update, (bool, np.bool_))):  # not 0 or 1
            raise ValueError(f"fused_update must be None, True or False, got {self.fused_update!r}")
        if self.fused_update is not None:
            self.fused_update = bool(self.fused_update)
        if not self.behaviour_std_eps > 0.0:
            raise ValueError(f"behaviour_std_eps must be > 0, got {self.behaviour_std_eps}")
        if not (self.action_noise_scale + self.action_noise_floor) > 0.0:
            raise ValueError("action_noise_scale + action_noise_floor must be > 0 (the behaviour policy needs a std)")

    def _setup_model(self) -> None:
        self._check_arguments()
        self._setup_lr_schedule()
        self.actor_lr_schedule = FloatSchedule(self.actor_learning_rate)
        self.set_random_seed(self.seed)
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, self.action_space, self.lr_schedule, **self.policy_kwargs
        )
        self.policy = self.policy.to(self.device)
        # The policy builds both optimisers at the critic's rate; train() keeps them on schedule
        update_learning_rate(self.policy.actor_optimizer, self.actor_lr_schedule(1.0))
        # The target network of the target passes, only where one is asked for (target_tau < 1)
        self.target_policy: ReMASTERPolicy | None = None
        if self.target_tau < 1.0:
            target: ReMASTERPolicy = self.policy_class(  # type: ignore[assignment]
                self.observation_space, self.action_space, self.lr_schedule, **self.policy_kwargs
            ).to(self.device)
            target.load_state_dict(self.policy.state_dict())
            target.set_training_mode(False)
            target.requires_grad_(False)
            self.target_policy = target
        if self.fused_update:  # asked for: say now where it cannot run
            self._fused_update()
        if self.replay_buffer is None:
            buffer_kwargs = {"max_episode_steps": self._max_episode_steps(), **self.replay_buffer_kwargs}
            self.replay_buffer = SequenceReplayBuffer(
                self.buffer_size,
                self.observation_space,
                self.action_space,
                state_sizes=self.policy.state_sizes,
                sequence_length=self.sequence_length,
                device=self.device,
                n_envs=self.n_envs,
                **buffer_kwargs,
            )
            # Saved with the model: a model loaded without its env builds the same buffer
            self.replay_buffer_kwargs = {
                **self.replay_buffer_kwargs,
                "pad_episodes": self.replay_buffer.pad_episodes,
                "unsampled_newest": self.replay_buffer.unsampled_newest,
            }
        self.level_gammas = self._resolve_gammas()
        self._convert_train_freq()
        self._noise_rng = np.random.default_rng(self.seed)
        self._ou_noise = AnnealedOUNoise(
            self.n_envs, int(np.prod(self.action_space.shape)), self.ou_theta, self.ou_clip, self._noise_rng
        )
        self._rollout_state: RNNState = self.policy.initial_state(self.n_envs)
        # Executed action components outside [-1, 1] (scaled), counted between two train() logs
        self._out_of_bounds = np.zeros(2, dtype=np.int64)  # [outside, all]
        self._apply_noise_schedules()

    def _max_episode_steps(self) -> int | None:
        """The env's episode limit (``env.spec.max_episode_steps``); None without an env or a limit."""
        if self.env is None:
            return None
        try:
            spec = self.env.get_attr("spec", indices=[0])[0]
        except AttributeError:
            return None
        limit = getattr(spec, "max_episode_steps", None)
        return int(limit) if limit else None

    def _resolve_gammas(self) -> tuple[float, ...]:
        n_levels = self.policy.core.n_levels
        if self.gamma is None:
            if not 0.0 < self.discount_k <= 1.0:
                raise ValueError(f"discount_k must be in (0, 1], got {self.discount_k}")
            gammas = tuple(1.0 - self.discount_k / tau for tau in self.policy.core.timescales)
        elif isinstance(self.gamma, (int, float)):
            gammas = (float(self.gamma),) * n_levels
        else:
            gammas = tuple(float(g) for g in self.gamma)
        if len(gammas) != n_levels or any(not 0.0 <= g < 1.0 for g in gammas):
            raise ValueError(f"gamma must be in [0, 1), one value or one per level ({n_levels}), got {self.gamma}")
        return gammas

    @property
    def episode_num(self) -> int:
        """Episodes finished so far (summed over envs), over every ``learn`` call of the model."""
        return self._episode_num

    # ----- schedules (their computation: NoiseSchedules) ----------------------------------------------
    def restart_schedules(
        self,
        action_noise_decay: float | Schedule | None = None,
        neuronal_noise_decay: float | Schedule | None = None,
        noise_schedule_unit: str | None = None,
    ) -> None:
        """
        Restart both noise schedules and the warm-up from the next step, as at the start of a
        relearning phase; weights, optimiser state and the replay buffer are left alone (empty the
        buffer with ``model.replay_buffer.reset()``). A decay given as a schedule of the progress
        follows the progress of ``learn``, which a restart does not change.

        :param action_noise_decay: New decay of the action noise, a rate or a schedule as in the
            constructor (``None`` keeps it).
        :param neuronal_noise_decay: New decay of the neuronal noise (``None`` keeps it).
        :param noise_schedule_unit: New unit of the rates, ``"episode"`` or ``"step"`` (``None`` keeps it).
        """
        previous = (self.action_noise_decay, self.neuronal_noise_decay, self.noise_schedule_unit)
        if action_noise_decay is not None:
            self.action_noise_decay = action_noise_decay
        if neuronal_noise_decay is not None:
            self.neuronal_noise_decay = neuronal_noise_decay
        if noise_schedule_unit is not None:
            self.noise_schedule_unit = noise_schedule_unit
        try:
            self._check_arguments()
        except ValueError:  # a refused value must not stay in the model for the next learn()
            self.action_noise_decay, self.neuronal_noise_decay, self.noise_schedule_unit = previous
            raise
        self._schedule_start_episode = self._episode_num
        self._warmup_start_timestep = self.num_timesteps
        self._apply_noise_schedules()

    # ----- collection ------------------------------------------------------------------------------
    @property
    def acting_inputs(self) -> ActingInputs:
        """
        The observation, episode-start flags and recurrent state behind the most recent action of
        training. In a callback's ``_on_step`` they are those of the step just taken (the step is
        stored, and the rollout moves on, after the callbacks).
        """
        starts = np.asarray(self._last_episode_starts, dtype=bool).reshape(-1)
        # tuple(): the kernels' step keeps a lazy sequence of the tensors
        return ActingInputs(self._last_obs, starts, tuple(self._next_rollout_state))  # type: ignore[arg-type]

    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        Act with the policy and the exploration noise (also during the warm-up, so that the stored
        states are the network's). Keeps the new state and the behaviour log-density for
        ``_store_transition``, and counts the executed components outside [-1, 1].
        """
        amplitude = self._apply_noise_schedules()
        episode_starts = np.asarray(self._last_episode_starts, dtype=bool)
        policy = self.policy
        means, self._next_rollout_state = policy.act(self._last_obs, self._rollout_state, episode_starts)  # type: ignore[arg-type]
        space = policy.action_space
        explored = self._ou_noise.step(
            means,
            episode_starts,
            amplitude,
            amplitude + self.behaviour_std_eps,
            space.low,  # type: ignore[attr-defined]
            space.high,  # type: ignore[attr-defined]
            compiled=policy.backend.compiled_exploration,
        )
        self._out_of_bounds[0] += explored.out_of_bounds
        self._out_of_bounds[1] += explored.scaled_action.size
        self._behaviour_log_prob = explored.log_prob
        return explored.action, explored.scaled_action

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """
        Store the step with its recurrent state, episode start and behaviour log-density, then move
        the rollout state on (the env auto-resets, so ``dones`` mark the next episode starts).
        """
        # Store the unnormalised observation and reward, as SB3 does
        if self._vec_normalize_env is not None:
            new_obs_ = self._vec_normalize_env.get_original_obs()
            reward_ = self._vec_normalize_env.get_original_reward()
        else:
            self._last_original_obs, new_obs_, reward_ = self._last_obs, new_obs, reward
        # The VecEnv already reset finished envs: the true next observation is in the info (an array's
        # copy() is deepcopy's result, at a tenth of its cost)
        next_obs = new_obs_.copy() if isinstance(new_obs_, np.ndarray) else deepcopy(new_obs_)
        for i, done in enumerate(dones):
            if done and infos[i].get("terminal_observation") is not None:
                terminal_obs = infos[i]["terminal_observation"]
                if self._vec_normalize_env is not None:
                    terminal_obs = self._vec_normalize_env.unnormalize_obs(terminal_obs)
                next_obs[i] = terminal_obs  # type: ignore[index]
        assert isinstance(replay_buffer, SequenceReplayBuffer)
        replay_buffer.add(
            self._last_original_obs,  # type: ignore[arg-type]
            next_obs,  # type: ignore[arg-type]
            buffer_action,
            reward_,
            dones,
            infos,
            rnn_state=tuple(state_arrays(self._next_rollout_state)),
            episode_start=self._last_episode_starts,  # type: ignore[arg-type]
            behaviour_log_prob=self._behaviour_log_prob,
        )
        self._last_obs = new_obs  # type: ignore[assignment]
        if self._vec_normalize_env is not None:
            self._last_original_obs = new_obs_
        self._rollout_state = self._next_rollout_state
        self._last_episode_starts = dones  # SB3 issue #2011: off-policy algorithms never set this

    # ----- training --------------------------------------------------------------------------------
    def train(self, gradient_steps: int, batch_size: int = 16) -> None:
        if gradient_steps == 0:  # nothing to update, and no statistics to log
            return
        self.policy.set_training_mode(True)
        self._apply_noise_schedules()
        self._update_learning_rate(self.policy.critic_optimizer)
        actor_rate = self.actor_lr_schedule(self._current_progress_remaining)
        update_learning_rate(self.policy.actor_optimizer, actor_rate)
        self.logger.record("train/actor_learning_rate", actor_rate)  # SB3's train/learning_rate is the critic's
        stats = []
        for _ in range(gradient_steps):
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            stats.append(self.gradient_step(data))
            self._n_updates += 1
        # Means over this call's gradient steps; each TensorBoard dump holds the last call's
        mean = stats[0] if len(stats) == 1 else UpdateStats(*(th.stack(values).mean(0) for values in zip(*stats)))
        record = self.logger.record
        record("train/n_updates", self._n_updates, exclude="tensorboard")
        record("train/critic_loss", mean.critic_loss.item())
        record("train/actor_loss", mean.actor_loss.item())
        record("train/rho_mean", mean.rho_mean.item())
        record("train/rho_clipped_fraction", mean.rho_clipped_fraction.item())
        for level, loss in enumerate(mean.value_losses.tolist()):
            record(f"train/value_loss_level_{level + 1}", loss)
        record("train/critic_grad_norm", mean.critic_grad_norm.item())
        record("train/actor_grad_norm", mean.actor_grad_norm.item())
        for dim, share in enumerate(mean.mean_saturation.tolist()):
            record(f"train/mean_saturation_dim_{dim}", share)
        record("train/actor_target_distance", mean.actor_target_distance.item())
        record("train/action_noise", self.action_noise_amplitude)
        record("train/neuronal_noise", self.neuronal_noise_multiplier)
        buffer = self.replay_buffer
        record("replay/stored_transitions", buffer.stored_transitions)
        record("replay/data_age_episodes", buffer.finished_episodes - buffer.mean_stored_episode)
        outside, total = self._out_of_bounds
        if total:
            # The share over the steps since the previous train(), averaged by the logger over the
            # train() calls until its next dump
            self.logger.record_mean("rollout/actions_out_of_bounds", outside / total)
            self._out_of_bounds[:] = 0

    def compute_targets(
        self, data: SequenceReplayBufferSamples, noise: Sequence[th.Tensor | None] | None = None
    ) -> TrainingTargets:
        """
        Critic and actor targets of a batch of windows, from the two no-grad target passes of
        ``ReMASTERPolicy.replay`` (the target network's if there is one), each with its own
        neuronal noise: pass A gives V(s_t) and the mean, pass B gives V(s_t+1).

        :param data: Windows from the replay buffer.
        :param noise: Optional standard-normal neuronal noise per level, (seq_len + 1, 2 * n_seq, size).
        :return: The targets and the importance ratios.
        """
        network = self.policy if self.target_policy is None else self.target_policy
        replay = network.replay(
            data.observations, data.next_observations, data.initial_states, noise, **self._pass_b_start(data)
        )
        return self.targets_from_replay(data, replay)

    def _pass_b_start(self, data: SequenceReplayBufferSamples) -> dict[str, Any]:
        if not self.pass_b_from_stored_state:
            return {}
        if data.first_step_states is None or data.stored_next_start is None:
            raise ValueError("pass_b_from_stored_state=True needs samples with first_step_states and stored_next_start")
        return dict(next_start_states=data.first_step_states, next_start_stored=data.stored_next_start)

    @th.no_grad()
    def targets_from_replay(self, data: SequenceReplayBufferSamples, replay: ReplayOutputs) -> TrainingTargets:
        """
        The update's targets from the values and means of the replay passes (``update.compute_targets``).

        Per level l, the one-step TD error ``delta_l = r + gamma_l (1 - done) V_l(s_t+1) - V_l(s_t)``
        (time-outs have done = 0 and bootstrap), the critic target ``V_l + rho delta_l`` with the
        importance ratio ``rho = pi(a|s) / mu(a|s)`` of the current over the behaviour policy,
        truncated at ``rho_max``, and the actor target, a step of ``rho delta_1 grad log pi`` on
        the mean: ``mean + rho delta_1 (a - mean) / (2 sigma^2)``, clipped to ``actor_target_clip``.

        :param data: The windows.
        :param replay: The target passes over them.
        """
        return update.compute_targets(
            data,
            replay,
            self.level_gammas,
            self.action_noise_amplitude + self.behaviour_std_eps,
            self.rho_max,
            self.single_value,
            self.actor_target_clip,
        )

    def gradient_step(self, data: SequenceReplayBufferSamples) -> UpdateStats:
        """
        One update on a batch of windows: the targets, both losses' gradients from one training
        pass, and both optimisers' steps; then ``_on_gradient_step``.

        :param data: Windows from the replay buffer.
        :return: The update's statistics.
        """
        fused = self._fused_update()
        if fused is not None:
            return self._fused_gradient_step(fused, data)
        policy = self.policy
        mask = data.mask
        seq_len, n_seq = mask.shape
        # Fresh neuronal noise for the three passes (targets A and B, training), drawn at once
        noise = policy.core.draw_noise(seq_len + 1, 3 * n_seq, self.device)
        # The training pass's block of it: the window's steps, the last n_seq columns
        training_noise = [None if n is None else n[:-1, 2 * n_seq :] for n in noise]
        if self.target_policy is None:
            # The training pass joins the target passes in one batched no-grad pass
            replay = policy.replay(
                data.observations,
                data.next_observations,
                data.initial_states,
                noise,
                with_training_pass=True,
                **self._pass_b_start(data),
            )
        else:  # the target passes on the target network, the training pass on the network trained
            replay = self.target_policy.replay(
                data.observations,
                data.next_observations,
                data.initial_states,
                [None if n is None else n[:, : 2 * n_seq] for n in noise],
                **self._pass_b_start(data),
            )
            replay = replay._replace(**policy.training_pass(data.observations, data.initial_states, training_noise))
        targets = self.targets_from_replay(data, replay)
        terms: list[update.Losses] = []

        def head_gradients(values: th.Tensor, means: th.Tensor):
            # Both losses of the training pass and their gradients by its values and means
            terms.append(update.losses(targets, values, means, mask, self.critic_loss_scale, self.actor_loss_scale))
            loss = terms[-1]
            return (loss.critic_loss, loss.actor_loss), (loss.value_grad, None), (None, loss.mean_grad)

        (critic_loss, actor_loss), (critic_grads, actor_grads) = policy.training_gradients(
            data.observations,
            data.initial_states,
            head_gradients,
            training=replay,
            noise=training_noise,
        )
        diagnostics = terms[-1]
        if not (math.isfinite(critic_loss.item()) and math.isfinite(actor_loss.item())):
            raise NonFiniteLossError(
                f"ReMASTER stopped: non-finite loss (critic_loss={critic_loss.item()}, actor_loss="
                f"{actor_loss.item()}) at update {self._n_updates}; the weights were not changed"
            )
        # Two optimisers over all parameters, each with the gradient of its own loss (as the authors' code)
        params = policy.trainable_parameters()
        grad_norms = []
        for optimizer, grads in ((policy.critic_optimizer, critic_grads), (policy.actor_optimizer, actor_grads)):
            for param, grad in zip(params, grads):
                param.grad = grad
            if self.max_grad_norm < math.inf:  # clip_grad_norm_ returns the norm before clipping
                grad_norms.append(th.nn.utils.clip_grad_norm_(params, self.max_grad_norm))
            else:
                grad_norms.append(total_norm([grad for grad in grads if grad is not None]))
            optimizer.step()
        for param in params:
            param.grad = None
        if self.target_policy is not None:
            polyak_update(policy.parameters(), self.target_policy.parameters(), self.target_tau)

        n_live = mask.sum().clamp(min=1.0)
        with th.no_grad():
            stats = UpdateStats(
                critic_loss=critic_loss.detach(),
                actor_loss=actor_loss.detach(),
                rho_mean=(targets.rho * mask).sum() / n_live,
                rho_clipped_fraction=(targets.rho_clipped.float() * mask).sum() / n_live,
                value_losses=diagnostics.value_losses,
                critic_grad_norm=grad_norms[0],
                actor_grad_norm=grad_norms[1],
                mean_saturation=diagnostics.mean_saturation,
                actor_target_distance=diagnostics.actor_target_distance,
            )
        self._on_gradient_step(data, targets, stats, replay)
        return stats

    def _fused_update_unavailable(self) -> str | None:
        """Why the fused update cannot run here (None: it can); no side effects."""
        # The fused update computes in one call what these methods compute: an override would not run
        for name in ("_on_gradient_step", "targets_from_replay"):
            if getattr(type(self), name) is not getattr(ReMASTER, name):
                return f"{name} is overridden"
        for name in ("replay", "training_pass", "training_gradients", "gradients_from_heads", "heads"):
            if getattr(type(self.policy), name) is not getattr(ReMASTERPolicy, name):
                return f"the policy's {name} is overridden"
        for name, network, trained in (("policy", self.policy, True), ("target network", self.target_policy, False)):
            reason = None if network is None else fused_update_unavailable(network, trained)
            if reason is not None:
                return f"{reason} ({name})"
        if self._target_dtype_differs():
            return "it needs the target network in the policy's dtype"
        return None

    def _target_dtype_differs(self) -> bool:
        """Whether a target network is there in another dtype than the policy's (the fused update needs one)."""
        return self.target_policy is not None and (
            self.target_policy.action_head.weight.dtype != self.policy.action_head.weight.dtype
        )

    @property
    def fused_update_in_use(self) -> bool:
        """Whether ``gradient_step`` runs as one compiled call now (see ``fused_update``)."""
        return self.fused_update is not False and self._fused_update_unavailable() is None

    def _fused_update(self) -> FusedUpdate | None:
        """The policy's fused update where this update can run it (``fused_update``), else None."""
        if self.fused_update is False:
            return None
        fused = self.policy.__dict__.get("_fused_update_cache")
        if fused is None or not fused.still_valid():  # checked (and made) again only after a change
            fused = None if self._fused_update_unavailable() is not None else self.policy.fused_update()
        if fused is not None and self.target_policy is not None:
            usable = not self._target_dtype_differs() and self.target_policy.fused_update(trained=False) is not None
            fused = fused if usable else None
        if fused is None and self.fused_update:
            raise ValueError(f"fused_update=True, but the fused update cannot run: {self._fused_update_unavailable()}")
        return fused

    def _fused_gradient_step(
        self, fused: FusedUpdate, data: SequenceReplayBufferSamples, noise: np.ndarray | None = None
    ) -> UpdateStats:
        """
        ``gradient_step`` as one compiled call (``common.fused_update``: ``mtsrnn_update_kernel`` or
        ``lstm_update_kernel``).

        :param fused: The policy's fused update.
        :param data: The windows.
        :param noise: Given neuronal noise (the kernel's ``noise``: the tests'), else drawn in the kernel.
        """
        n_levels = self.policy.core.n_levels
        config = self._fused_config
        if config is None or config.shape[0] != n_levels + fused_config_size():
            config = self._fused_config = np.zeros(n_levels + fused_config_size())
        fill_fused_config(
            config,
            self.level_gammas,
            self.action_noise_amplitude + self.behaviour_std_eps,
            self.rho_max,
            self.single_value,
            self.actor_target_clip,
            self.critic_loss_scale,
            self.actor_loss_scale,
            self.max_grad_norm,
        )
        stats = np.empty(fused_stats_size(n_levels, self.action_space.shape[0]))  # type: ignore[index]
        target = None if self.target_policy is None else self.target_policy.fused_update(trained=False)
        # This update's neuronal noise: a seed from torch's generator (saved with the run's state);
        # none drawn where no pass has noise (the LSTM, noise_std=0), as the unfused update draws none
        seed = int(th.randint(0, 2**62, (1,)).item()) if fused.draws_noise(target) else 0
        if self._pass_b_start(data) == {}:
            data = data._replace(first_step_states=None, stored_next_start=None)
        if fused(data, config, stats, target=target, seed=seed, noise=noise) != 0:
            raise NonFiniteLossError(
                f"ReMASTER stopped: non-finite loss (critic_loss={stats[0]}, actor_loss={stats[1]}) at update "
                f"{self._n_updates}; the weights were not changed"
            )
        if self.target_policy is not None:
            polyak_update(self.policy.parameters(), self.target_policy.parameters(), self.target_tau)
        return fused_stats(stats, n_levels, self.policy.action_head.weight.dtype)

    def _on_gradient_step(
        self,
        data: SequenceReplayBufferSamples,
        targets: TrainingTargets,
        stats: UpdateStats,
        replay: ReplayOutputs | None = None,
    ) -> None:
        """
        Called after every gradient step, after both optimiser steps; does nothing. Override it in a
        subclass to record or act on updates (``examples/collapse_counterfactual.py`` does). An
        override keeps the update in parts (the fused update has no replay passes to give it), whose
        neuronal noise is torch's: a seeded run then differs from the same run without it.

        :param data: The update's batch of windows.
        :param targets: Its targets.
        :param stats: Its statistics.
        :param replay: The replay passes the targets came from (with the training pass).
        """

    # ----- learn -----------------------------------------------------------------------------------
    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        if reset_num_timesteps:
            self._schedule_start_episode = 0
            self._warmup_start_timestep = 0
        total_timesteps, callback = super()._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        assert self.env is not None
        if self._rollout_state[0].shape[0] != self.env.num_envs:
            self._rollout_state = self.policy.initial_state(self.env.num_envs)
        if self._ou_noise.noise.shape[0] != self.env.num_envs:
            self._ou_noise = AnnealedOUNoise(
                self.env.num_envs, self._ou_noise.noise.shape[1], self.ou_theta, self.ou_clip, self._noise_rng
            )
        return total_timesteps, callback

    def learn(  # type: ignore[override]
        self: SelfReMASTER,
        total_timesteps: int | None = None,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "ReMASTER",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        max_episodes: int | None = None,
    ) -> SelfReMASTER:
        """
        Train the model.

        :param total_timesteps: Env steps to train for. With neither budget given, the paper's
            phase 1: 12,000 episodes.
        :param callback: Callback(s) called at every step with state of the algorithm.
        :param log_interval: Log every ``log_interval`` episodes.
        :param tb_log_name: The name of the run for TensorBoard logging.
        :param reset_num_timesteps: Whether to reset the step and episode counters (and with them the
            noise schedules and the warm-up).
        :param progress_bar: Display a progress bar (of episodes under an episode budget).
        :param max_episodes: Stop once this many episodes (summed over envs) have finished; may be
            combined with ``total_timesteps`` (whichever comes first).
        :return: the trained model
        """
        if total_timesteps is None and max_episodes is None:
            max_episodes = PAPER_PHASE1_EPISODES
        if max_episodes is not None and not (isinstance(max_episodes, (int, np.integer)) and max_episodes >= 1):
            raise ValueError(f"max_episodes must be an integer >= 1, got {max_episodes!r}")
        if total_timesteps is None:
            total_timesteps = np.iinfo(np.int64).max // 2  # unbounded: the episode budget stops
        if callback is None:
            callbacks: list[BaseCallback] = []
        elif isinstance(callback, list):
            callbacks = list(callback)
        else:
            callbacks = [callback if isinstance(callback, BaseCallback) else ConvertCallback(callback)]
        if max_episodes is not None and progress_bar:
            callbacks.append(EpisodeProgressBar(max_episodes))
            progress_bar = False

        total_timesteps, callback = self._setup_learn(
            total_timesteps, callbacks, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        assert self.env is not None
        episodes_at_start = self._episode_num
        self._episode_budget = None if max_episodes is None else (episodes_at_start, max_episodes)

        # An episode budget is checked after each rollout of `train_freq` steps, so the last rollout
        # may begin the next episode; every collected step is stored.
        while self.num_timesteps < total_timesteps and (
            max_episodes is None or self._episode_num - episodes_at_start < max_episodes
        ):
            rollout = self.collect_rollouts(
                self.env,
                train_freq=self.train_freq,  # type: ignore[arg-type]
                action_noise=None,
                callback=callback,
                learning_starts=self.learning_starts,
                replay_buffer=self.replay_buffer,
                log_interval=log_interval,
            )
            if not rollout.continue_training:
                break
            # The warm-up counts from the start of the current phase (restart_schedules)
            # ... and until the buffer holds a row it may sample (its newest rows are held back)
            warm = self.num_timesteps - self._warmup_start_timestep > self.learning_starts
            if warm and self.replay_buffer.can_sample:
                # gradient_steps=-1: as many gradient steps as env steps in the rollout (as SB3)
                gradient_steps = self.gradient_steps if self.gradient_steps >= 0 else rollout.episode_timesteps
                if gradient_steps > 0:
                    self.train(batch_size=self.batch_size, gradient_steps=gradient_steps)

        callback.on_training_end()
        return self

    def _update_current_progress_remaining(self, num_timesteps: int, total_timesteps: int) -> None:
        # Under an episode budget, progress (for learning-rate schedules) counts episodes
        budget = getattr(self, "_episode_budget", None)
        if budget is None or total_timesteps < np.iinfo(np.int64).max // 4:
            super()._update_current_progress_remaining(num_timesteps, total_timesteps)
        else:
            episodes_at_start, max_episodes = budget
            self._current_progress_remaining = 1.0 - (self._episode_num - episodes_at_start) / max_episodes

    def set_episode_budget(self, episodes_at_start: int, max_episodes: int) -> None:
        """
        Count the progress of the ``learn`` under way (``_current_progress_remaining``, which the
        learning-rate schedules read) as a budget of ``max_episodes`` episodes from episode
        ``episodes_at_start``. For a resumed run, whose ``learn`` was given only the episodes left:
        called from a callback once that ``learn`` runs (``_on_rollout_start``), with the budget's
        original start and size, the schedules go on as in the uninterrupted ``learn``. When
        ``learn`` stops is not changed.
        """
        if not (isinstance(max_episodes, (int, np.integer)) and max_episodes >= 1):  # the progress divides by it
            raise ValueError(f"max_episodes must be an integer >= 1, got {max_episodes!r}")
        self._episode_budget = (int(episodes_at_start), int(max_episodes))

    # ----- saving ----------------------------------------------------------------------------------
    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "actor_lr_schedule",
            "_rollout_state",
            "_next_rollout_state",
            "_ou_noise",
            "_behaviour_log_prob",
            "_noise_levels_cache",
            "_fused_config",
            "target_policy",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts = ["policy", "policy.critic_optimizer", "policy.actor_optimizer"]
        if self.target_policy is not None:
            state_dicts.append("target_policy")
        return state_dicts, []


def total_norm(tensors: Sequence[th.Tensor]) -> th.Tensor:
    """
    The L2 norm of all the tensors together, as ``th.nn.utils.get_total_norm`` computes it (the
    same operations), without its grouping by device and dtype: all on one device, in one dtype.

    :param tensors: The tensors, e.g. a loss's gradients.
    :return: A 0-d tensor (0 for no tensors).
    """
    if not tensors:
        return th.zeros(())
    return th.linalg.vector_norm(th.stack(th._foreach_norm(list(tensors))))
