"""The sequential target-reaching task of the ReMASTER paper (the authors' ``TaskT``).

A two-wheeled robot on a 15 x 15 walled field must touch three coloured targets (red, green, blue)
in a given order. It only senses distances and bearings to the targets, its distances to the walls
along its heading, and the reward of the step just taken, so it must remember which targets it has
already reached: the task is a POMDP.

Defaults follow the authors' original code where it differs from the paper text; each difference is
a named constructor argument (see ``docs/env-paper-vs-code.md``).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any, SupportsFloat

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded

__all__ = ["COLOURS", "COLOUR_NAMES", "RENDER_COLOURS", "SequentialTargetsEnv", "check_sequence"]

#: Colour letters in observation order. The observation always lists R, G, B in this order,
#: whatever the rewarded sequence.
COLOURS = ("R", "G", "B")
#: Rejected draws of one target before the placement starts over from red (at the defaults two
#: placed targets reject a draw with probability below 0.79, so 1,000 in a row never happen there)
MAX_PLACEMENT_ATTEMPTS = 1000

_TWO_PI = 2.0 * math.pi
_INF = math.inf

#: The targets' colours as the env renders them (RGB, uint8): the one definition, which the
#: analysis figures use too.
RENDER_COLOURS = {"R": (220, 40, 40), "G": (30, 160, 60), "B": (40, 80, 220)}
#: The colour each letter stands for.
COLOUR_NAMES = {"R": "red", "G": "green", "B": "blue"}
# Other rendering colours (RGB, uint8).
_BACKGROUND = (245, 245, 240)
_TARGET_AREA = (228, 228, 222)
_WALL = (60, 60, 60)
_TRAIL = (150, 150, 150)
_ROBOT = (30, 30, 30)
_HEADING = (250, 200, 40)


def check_sequence(sequence: Any, name: str = "sequence") -> str:
    """
    A target order: a string of 1 to 3 distinct letters from ``COLOURS`` (the env's ``sequence``
    and every protocol phase's); raises ``ValueError`` otherwise.

    :param sequence: The value to check.
    :param name: What it is, for the error message.
    :return: ``sequence``.
    """
    if (
        not isinstance(sequence, str)
        or not 1 <= len(sequence) <= 3
        or any(letter not in COLOURS for letter in sequence)
        or len(set(sequence)) != len(sequence)
    ):
        raise ValueError(
            f"{name} must be a string of 1 to 3 distinct letters from 'RGB' in the order to reach "
            f"them, e.g. 'RGB', 'GBR', 'BGR', 'RG' or 'R'; got {sequence!r}"
        )
    return sequence


def _finite_float(value: Any, name: str) -> float:
    try:
        result = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(result):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return result


def _positive_float(value: Any, name: str, allow_inf: bool = False) -> float:
    try:
        result = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number, got {value!r}") from None
    if not result > 0 or (math.isinf(result) and not allow_inf):
        kind = "positive (inf allowed)" if allow_inf else "positive and finite"
        raise ValueError(f"{name} must be {kind}, got {value!r}")
    return result


def _int_in_range(value: Any, name: str, low: int, high: float) -> int:
    # bool is an int subclass; reject it (and floats) explicitly.
    is_int = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if not is_int or not low <= value <= high:
        allowed = f">= {low}" if math.isinf(high) else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be an int {allowed}, got {value!r}")
    return int(value)


class SequentialTargetsEnv(gymnasium.Env):
    """Sequential target-reaching task (``SequentialTargets-v0``), as in the authors' code.

    **Field and placement.** The field is ``[0, field_size]^2`` (15 x 15). At reset the robot is
    placed uniformly on the whole field with a heading uniform on ``[0, 2 pi)`` (it may start inside
    a target). The targets are sampled uniformly in the central ``target_area x target_area`` square
    by rejection, red first, then green, then blue, until every pair's squared distance exceeds
    ``min_target_distance ** 2``. All three targets are always placed, even for a shorter
    ``sequence``, so the observation layout never changes. ``reset(options=...)`` can place the scene
    exactly (see :meth:`reset`).

    **Action** ``(a1, a2)``, nominally in ``[-1, 1]^2`` (one unit is 180 degrees of wheel rotation;
    ``a1`` acts as the right wheel). As in the original, executed actions outside the box are
    accepted (an agent's mean plus exploration noise); only a NaN or infinite action is rejected.
    With the heading ``theta`` from before the turn:

    * ``dx = clip(speed * cos(theta) * (a1 + a2) / 2, +-max_displacement)``, same for ``dy`` with
      ``sin`` (the clip is per axis, so a diagonal step can reach ``0.8 * sqrt(2)``);
    * ``theta <- (theta + clip(rotation_gain * (a1 - a2), +-max_turn)) mod 2 pi``.

    **Walls.** If the new position leaves the field, the step's reward is ``wall_penalty`` (-0.1),
    the whole move is undone, the turn is kept and no target is checked on that step.

    **Reward.** Only the next target of ``sequence`` counts: when the robot ends a step strictly
    within ``target_radius`` of it, it pays ``reward_scales[k] / (1 + d)``, where ``k`` is the
    target's *position* in the sequence (not its colour) and ``d`` its distance. Each target pays
    once, at most one target is scored per step, and touching a target out of order pays nothing and
    counts for nothing. Otherwise the reward is 0.

    **Observation** (12 float32 values, ``lambda = obs_scale``), with the default
    ``reward_obs_index=11``:

    ====== ======================================================================
    index  content
    ====== ======================================================================
    0-2    ``exp(-d_X / lambda)`` for X = R, G, B
    3, 4   ``exp(-dw / lambda)`` for the wall distance along the heading ray (front)
           and along the opposite ray (back)
    5-10   ``sin t_X, cos t_X`` for X = R, G, B, where ``t_X`` is the bearing of
           target X relative to the heading, counter-clockwise
    11     ``r_prev``: the reward of the step just taken (0 after reset)
    ====== ======================================================================

    With ``reward_obs_index=5`` (the paper's layout) ``r_prev`` is element 5 and the bearings
    move to 6-11.

    **Episodes.** ``terminated`` is True only at the step that reaches the last target of the
    sequence. This class never truncates: the registered ``SequentialTargets-v0`` adds a 128-step
    :class:`gymnasium.wrappers.TimeLimit`, so a direct ``SequentialTargetsEnv()`` runs until the
    sequence is completed (wrap it in ``TimeLimit`` yourself if needed). ``info["is_success"]`` is
    present at every step (SB3 reads it at episode end): True from the step that completes the
    sequence on, if that took at most ``success_steps`` steps (the paper's footnote: 50), else False.

    **Info** (at reset and every step): ``robot_position`` ``(x, y)``, ``heading`` (radians in
    ``[0, 2 pi)``), ``target_positions`` ``{"R": (x, y), "G": ..., "B": ...}``, ``n_reached`` (targets
    of the sequence reached so far), ``reached`` (their colour letters, in sequence order) and
    ``is_success``.

    All randomness comes from ``self.np_random`` (seeded by ``reset(seed=...)``).

    :param sequence: the order in which targets must be reached: 1 to 3 distinct letters from
        ``"RGB"``, e.g. ``"RGB"`` (phase 1), ``"GBR"`` (phase 2), ``"BGR"`` (phase 3), ``"R"``.
    :param render_mode: ``None``, ``"rgb_array"`` (``render()`` returns an ``H x W x 3`` uint8 frame)
        or ``"human"`` (a matplotlib window, refreshed at every step; on a non-interactive backend
        such as Agg the frame is drawn but not shown, with one warning).
    :param obs_scale: the length scale ``lambda`` of the ``exp(-d / lambda)`` observations.
        Code: 3.0; paper: 5.0.
    :param target_area: side of the central square in which targets are placed.
        Code: 4.0 (``[5.5, 9.5]^2``); paper: 8.0.
    :param min_target_distance: targets are re-sampled until every pairwise distance exceeds this
        (the test is on squared distances, strict). Code: ``sqrt(2)``; paper: 2.0.
    :param speed: translation per action unit, ``speed * (a1 + a2) / 2``. Code: 0.8; paper: wheel
        radius 0.25 times 180 degrees, ``pi / 4 ~ 0.785``.
    :param rotation_gain: turn in radians per unit of ``a1 - a2``. Code: 1.0 (so ``(1, -1)`` turns
        2 rad); paper: wheel travel ``pi / 4`` over an axle of 1, i.e. ``pi / 4 ~ 0.785`` (90 degrees
        at most for actions in ``[-1, 1]``).
    :param max_turn: the turn of one step is clipped to ``[-max_turn, max_turn]``. Code: ``pi``;
        the paper states no clip.
    :param max_displacement: each of ``dx``, ``dy`` is clipped to ``[-max_displacement,
        max_displacement]`` (``inf`` disables the clip). Code: 0.8; the paper states no clip.
    :param clip_actions: if True, clip each executed action component to ``[-1, 1]`` first, as the
        paper's wheel range ``[-180, 180]`` degrees says. Code: False (executed actions unclipped).
    :param reward_obs_index: position of ``r_prev`` in the observation (0 to 11); the other 11
        values keep their order. Code: 11 (last); paper: 5 (sixth).
    :param reward_scales: reward scale for each *position* in the sequence (first reached target
        uses ``reward_scales[0]``); needs at least ``len(sequence)`` entries. Code and paper:
        ``(0.8, 2.0, 5.0)``. A one-target ``"R"`` task therefore pays 0.8 / (1 + d).
    :param target_radius: a target is reached when the robot ends a step at a distance strictly
        below this. Code: 0.4 (strict); paper: 0.4 (``<=``).
    :param wall_penalty: the reward of a step that would leave the field. Code and paper: -0.1.
    :param field_size: side of the square field. Code and paper: 15.0.
    :param success_steps: an episode is a success (``info["is_success"]``) when the sequence is
        completed within this many steps. Paper footnote: 50 (the code computes no success).
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    #: Side of the rendered square frame, in pixels.
    render_size = 400

    def __init__(
        self,
        sequence: str = "RGB",
        render_mode: str | None = None,
        obs_scale: float = 3.0,
        target_area: float = 4.0,
        min_target_distance: float = math.sqrt(2.0),
        speed: float = 0.8,
        rotation_gain: float = 1.0,
        max_turn: float = math.pi,
        max_displacement: float = 0.8,
        clip_actions: bool = False,
        reward_obs_index: int = 11,
        reward_scales: Sequence[float] = (0.8, 2.0, 5.0),
        target_radius: float = 0.4,
        wall_penalty: float = -0.1,
        field_size: float = 15.0,
        success_steps: int = 50,
    ) -> None:
        super().__init__()
        self._sequence = check_sequence(sequence)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None, 'human' or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode

        self._field = _positive_float(field_size, "field_size")
        self._obs_scale = _positive_float(obs_scale, "obs_scale")
        self._target_area = _positive_float(target_area, "target_area")
        if self._target_area > self._field:
            raise ValueError(f"target_area must be at most field_size ({self._field}), got {target_area!r}")
        self._min_target_distance = _finite_float(min_target_distance, "min_target_distance")
        if self._min_target_distance < 0 or self._min_target_distance >= self._target_area:
            # Three points at pairwise distance > d fit in a square of side above d, so rejection
            # sampling (which starts over when the placed targets leave no room) terminates; beyond
            # that it could not.
            raise ValueError(
                f"min_target_distance must be in [0, target_area), got {min_target_distance!r}"
            )
        self._speed = _finite_float(speed, "speed")
        self._rotation_gain = _finite_float(rotation_gain, "rotation_gain")
        self._max_turn = _positive_float(max_turn, "max_turn", allow_inf=True)
        self._max_displacement = _positive_float(max_displacement, "max_displacement", allow_inf=True)
        if not isinstance(clip_actions, (bool, np.bool_)):
            raise ValueError(f"clip_actions must be a bool, got {clip_actions!r}")
        self._clip_actions = bool(clip_actions)
        self._reward_obs_index = _int_in_range(reward_obs_index, "reward_obs_index", 0, 11)
        try:
            scales = tuple(_finite_float(s, "reward_scales") for s in reward_scales)
        except TypeError:
            raise ValueError(f"reward_scales must be a sequence of numbers, got {reward_scales!r}") from None
        if len(scales) < len(self._sequence):
            raise ValueError(
                f"reward_scales needs one entry per position in sequence ({len(self._sequence)}), "
                f"got {reward_scales!r}"
            )
        self._reward_scales = scales[: len(self._sequence)]
        self._target_radius = _positive_float(target_radius, "target_radius")
        self._wall_penalty = _finite_float(wall_penalty, "wall_penalty")
        self._success_steps = _int_in_range(success_steps, "success_steps", 1, math.inf)

        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        # r_prev is 0, the wall penalty or scale / (1 + d) with d in [0, radius): within these bounds.
        r_low = min(0.0, self._wall_penalty, *self._reward_scales)
        r_high = max(0.0, self._wall_penalty, *self._reward_scales)
        low = [0.0] * 5 + [-1.0] * 6
        high = [1.0] * 11
        low.insert(self._reward_obs_index, r_low)
        high.insert(self._reward_obs_index, r_high)
        self.observation_space = spaces.Box(
            np.array(low, dtype=np.float32), np.array(high, dtype=np.float32), dtype=np.float32
        )

        # Derived constants used in the step.
        self._inv_scale = 1.0 / self._obs_scale
        self._radius_sq = self._target_radius**2
        self._half_speed = 0.5 * self._speed
        self._n_targets = len(self._sequence)
        # Index of each sequence position into the (R, G, B) target lists.
        self._sequence_index = tuple(COLOURS.index(letter) for letter in self._sequence)
        self._reached_prefixes = tuple(tuple(self._sequence[:k]) for k in range(self._n_targets + 1))

        # State; set by reset().
        self._needs_reset = True
        self._x = self._y = self._heading = 0.0
        self._cos = 1.0
        self._sin = 0.0
        self._tx = [0.0, 0.0, 0.0]
        self._ty = [0.0, 0.0, 0.0]
        self._target_positions: dict[str, tuple[float, float]] = {}
        self._n_reached = 0
        self._steps = 0
        self._success = False
        self._trail: list[tuple[float, float]] = []
        self._fig: Any = None
        self._image_artist: Any = None
        self._warned_headless = False

    # ------------------------------------------------------------------ properties

    @property
    def sequence(self) -> str:
        """The rewarded order of targets, e.g. ``"RGB"``."""
        return self._sequence

    @property
    def success_steps(self) -> int:
        """Completing the sequence within this many steps counts as success."""
        return self._success_steps

    @property
    def field_size(self) -> float:
        """Side of the square field ``[0, field_size]^2``."""
        return self._field

    @property
    def target_radius(self) -> float:
        """A target is reached when the robot ends a step at a distance strictly below this."""
        return self._target_radius

    # ------------------------------------------------------------------ reset

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode, optionally placing the scene.

        :param seed: seeds ``self.np_random`` (the only source of randomness).
        :param options: ``None`` or a dict with either or both keys:
            ``"robot": (x, y, heading_rad)`` (heading is wrapped into ``[0, 2 pi)``) and
            ``"targets": {"R": (x, y), "G": (x, y), "B": (x, y)}`` (all three colours). What is not
            given is sampled as usual. Positions must lie in the field ``[0, field_size]^2``;
            placed targets are not checked against ``min_target_distance``.
        :return: the first observation (``r_prev = 0``) and the info dict.
        """
        super().reset(seed=seed)
        robot, targets = self._parse_options(options)
        rng = self.np_random
        field = self._field

        if robot is None:
            x, y, heading = rng.random(3)
            x, y, heading = float(x) * field, float(y) * field, float(heading) * _TWO_PI
        else:
            x, y, heading = robot
        heading %= _TWO_PI
        if heading >= _TWO_PI:  # (-tiny) % 2pi rounds to 2pi
            heading = 0.0

        if targets is None:
            targets = self._sample_targets()
        self._tx = [float(targets[c][0]) for c in COLOURS]
        self._ty = [float(targets[c][1]) for c in COLOURS]
        self._target_positions = {c: (self._tx[i], self._ty[i]) for i, c in enumerate(COLOURS)}

        self._x, self._y, self._heading = float(x), float(y), float(heading)
        self._cos, self._sin = math.cos(self._heading), math.sin(self._heading)
        self._n_reached = 0
        self._steps = 0
        self._success = False
        self._needs_reset = False
        if self.render_mode is not None:
            self._trail = [(self._x, self._y)]

        obs = self._observation(0.0)
        if self.render_mode == "human":
            self.render()
        return obs, self._info()

    def _sample_targets(self) -> dict[str, tuple[float, float]]:
        """Rejection sampling as in the original: red, then green, then blue."""
        rng = self.np_random
        low = 0.5 * (self._field - self._target_area)
        side = self._target_area
        min_sq = self._min_target_distance**2
        placed: list[tuple[float, float]] = []
        attempts = 0
        while len(placed) < len(COLOURS):
            u, v = rng.random(2)
            point = (low + side * float(u), low + side * float(v))
            attempts += 1
            if all((point[0] - p[0]) ** 2 + (point[1] - p[1]) ** 2 > min_sq for p in placed):
                placed.append(point)
                attempts = 0
            elif attempts >= MAX_PLACEMENT_ATTEMPTS:
                # Targets already placed can leave no room for the next (a central red with a distance
                # near target_area / sqrt(2) or more): start over from red rather than loop forever
                placed, attempts = [], 0
        return dict(zip(COLOURS, placed))

    def _field_coordinate(self, value: Any, name: str) -> float:
        result = _finite_float(value, name)
        if not 0.0 <= result <= self._field:
            raise ValueError(f"{name} must lie in the field [0, {self._field:g}], got {value!r}")
        return result

    def _parse_options(
        self, options: Mapping[str, Any] | None
    ) -> tuple[tuple[float, float, float] | None, dict[str, tuple[float, float]] | None]:
        if options is None:
            return None, None
        if not isinstance(options, Mapping):
            raise ValueError(f"options must be a dict with keys 'robot' and/or 'targets', got {options!r}")
        unknown = set(options) - {"robot", "targets"}
        if unknown:
            raise ValueError(
                f"options has unknown key(s) {', '.join(sorted(map(repr, unknown)))}; "
                "allowed: 'robot', 'targets'"
            )
        robot = None
        if options.get("robot") is not None:
            value = options["robot"]
            if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 3:
                raise ValueError(f"options['robot'] must be (x, y, heading_rad), got {value!r}")
            robot = (
                self._field_coordinate(value[0], "options['robot'] x"),
                self._field_coordinate(value[1], "options['robot'] y"),
                _finite_float(value[2], "options['robot'] heading"),
            )
        targets = None
        if options.get("targets") is not None:
            value = options["targets"]
            if not isinstance(value, Mapping) or set(value) != set(COLOURS):
                raise ValueError(
                    "options['targets'] must be a dict with exactly the keys 'R', 'G', 'B', "
                    f"each (x, y); got {value!r}"
                )
            targets = {}
            for colour in COLOURS:
                point = value[colour]
                name = f"options['targets']['{colour}']"
                if isinstance(point, (str, bytes)) or not hasattr(point, "__len__") or len(point) != 2:
                    raise ValueError(f"{name} must be (x, y), got {point!r}")
                targets[colour] = (
                    self._field_coordinate(point[0], f"{name} x"),
                    self._field_coordinate(point[1], f"{name} y"),
                )
        return robot, targets

    # ------------------------------------------------------------------ step

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Move, check walls and targets, observe.

        :param action: ``(a1, a2)``; any finite values are accepted (see the class docstring).
        :return: ``(obs, reward, terminated, truncated, info)``; ``truncated`` is always False here.
        """
        if self._needs_reset:
            raise ResetNeeded("Call reset() before step().")
        try:
            a1, a2 = action
            a1 = float(a1)
            a2 = float(a2)
        except (TypeError, ValueError):
            a1, a2 = self._parse_action(action)
        # NaN fails both comparisons; checked before any state change.
        if not (-_INF < a1 < _INF and -_INF < a2 < _INF):
            raise ValueError(f"action must be finite, got {action!r}")
        if self._clip_actions:
            a1 = 1.0 if a1 > 1.0 else (-1.0 if a1 < -1.0 else a1)
            a2 = 1.0 if a2 > 1.0 else (-1.0 if a2 < -1.0 else a2)
        self._steps += 1

        # Translation uses the heading from before the turn; 0.5*a1 + 0.5*a2 cannot overflow.
        forward = self._half_speed * a1 + self._half_speed * a2
        m = self._max_displacement
        dx = forward * self._cos
        dy = forward * self._sin
        if dx != dx:  # inf * 0 with extreme speed: no motion along that axis
            dx = 0.0
        if dy != dy:
            dy = 0.0
        dx = m if dx > m else (-m if dx < -m else dx)
        dy = m if dy > m else (-m if dy < -m else dy)
        # gain*a1 - gain*a2 may be +-inf but never NaN; the clip handles inf.
        turn = self._rotation_gain * a1 - self._rotation_gain * a2
        mt = self._max_turn
        turn = mt if turn > mt else (-mt if turn < -mt else turn)
        heading = (self._heading + turn) % _TWO_PI
        if heading >= _TWO_PI:
            heading = 0.0
        self._heading = heading
        c = self._cos = math.cos(heading)
        s = self._sin = math.sin(heading)

        x = self._x + dx
        y = self._y + dy
        field = self._field
        reward = 0.0
        terminated = False
        if 0.0 <= x <= field and 0.0 <= y <= field:
            self._x = x
            self._y = y
            hit_wall = False
        else:
            # Wall: undo the whole move, keep the turn, check no target.
            x = self._x
            y = self._y
            reward = self._wall_penalty
            hit_wall = True

        tx, ty = self._tx, self._ty
        dxr, dyr = tx[0] - x, ty[0] - y
        dxg, dyg = tx[1] - x, ty[1] - y
        dxb, dyb = tx[2] - x, ty[2] - y
        d_sq = (dxr * dxr + dyr * dyr, dxg * dxg + dyg * dyg, dxb * dxb + dyb * dyb)

        k = self._n_reached
        if not hit_wall and k < self._n_targets:
            target_sq = d_sq[self._sequence_index[k]]
            if target_sq < self._radius_sq:
                reward = self._reward_scales[k] / (1.0 + math.sqrt(target_sq))
                k = self._n_reached = k + 1
                if k == self._n_targets:
                    terminated = True
                    self._success = self._steps <= self._success_steps
        elif k == self._n_targets:
            terminated = True  # stepping past the end: stay terminal

        if self.render_mode is not None:
            self._trail.append((x, y))

        obs = self._make_obs(x, y, c, s, d_sq, (dxr, dyr, dxg, dyg, dxb, dyb), reward)
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, False, self._info()

    @staticmethod
    def _parse_action(action: Any) -> tuple[float, float]:
        """Slow path for actions that are not a flat pair (e.g. shape (1, 2))."""
        try:
            flat = np.asarray(action, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"action must be two real numbers (a1, a2), got {action!r}") from None
        if flat.size != 2:
            raise ValueError(f"action must be two real numbers (a1, a2), got shape {np.shape(action)}")
        return float(flat[0]), float(flat[1])

    # ------------------------------------------------------------------ observation

    def _observation(self, reward: float) -> np.ndarray:
        x, y = self._x, self._y
        tx, ty = self._tx, self._ty
        deltas = (tx[0] - x, ty[0] - y, tx[1] - x, ty[1] - y, tx[2] - x, ty[2] - y)
        d_sq = (deltas[0] ** 2 + deltas[1] ** 2, deltas[2] ** 2 + deltas[3] ** 2, deltas[4] ** 2 + deltas[5] ** 2)
        return self._make_obs(x, y, self._cos, self._sin, d_sq, deltas, reward)

    def _make_obs(
        self,
        x: float,
        y: float,
        c: float,
        s: float,
        d_sq: tuple[float, float, float],
        deltas: tuple[float, ...],
        reward: float,
    ) -> np.ndarray:
        """Build the 12 values with scalar math and a single array allocation."""
        inv = self._inv_scale
        exp = math.exp
        sqrt = math.sqrt
        field = self._field

        # Wall distances along the heading ray (front) and the opposite ray (back); a zero
        # direction component never meets that pair of walls (inf).
        if c > 0.0:
            fx, bx = (field - x) / c, x / c
        elif c < 0.0:
            fx, bx = x / -c, (field - x) / -c
        else:
            fx = bx = _INF
        if s > 0.0:
            fy, by = (field - y) / s, y / s
        elif s < 0.0:
            fy, by = y / -s, (field - y) / -s
        else:
            fy = by = _INF
        front = fx if fx < fy else fy
        back = bx if bx < by else by

        values = [0.0] * 11
        for i in range(3):
            dsq = d_sq[i]
            ddx = deltas[2 * i]
            ddy = deltas[2 * i + 1]
            if dsq > 0.0:
                d = sqrt(dsq)
                values[i] = exp(-d * inv)
                # t = atan2(ddy, ddx) - heading, via the angle-difference identities (no trig).
                values[5 + 2 * i] = (ddy * c - ddx * s) / d
                values[6 + 2 * i] = (ddx * c + ddy * s) / d
            else:
                # On the target: atan2(0, 0) = 0, so t = -heading.
                values[i] = 1.0
                values[5 + 2 * i] = -s
                values[6 + 2 * i] = c
        values[3] = exp(-front * inv)
        values[4] = exp(-back * inv)
        values.insert(self._reward_obs_index, reward)
        return np.array(values, dtype=np.float32)

    def _info(self) -> dict[str, Any]:
        return {
            "robot_position": (self._x, self._y),
            "heading": self._heading,
            "target_positions": dict(self._target_positions),
            "n_reached": self._n_reached,
            "reached": self._reached_prefixes[self._n_reached],
            "is_success": self._success,
        }

    # ------------------------------------------------------------------ rendering

    def render(self) -> np.ndarray | None:
        """Draw the field, the targets (reached ones as rings), the robot's trail and the robot.

        :return: an ``H x W x 3`` uint8 frame for ``render_mode="rgb_array"``, else None.
        """
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' or 'human'."
            )
            return None
        if self._needs_reset:
            raise ResetNeeded("Call reset() before render().")
        frame = self._render_frame()
        if self.render_mode == "rgb_array":
            return frame
        self._show(frame)
        return None

    def _render_frame(self) -> np.ndarray:
        size = self.render_size
        scale = size / self._field
        img = np.empty((size, size, 3), dtype=np.uint8)
        img[:] = _BACKGROUND

        def to_px(x: float, y: float) -> tuple[float, float]:
            # Image rows grow downwards; world y grows upwards.
            return x * scale, (self._field - y) * scale

        # Target area.
        lo = 0.5 * (self._field - self._target_area) * scale
        hi = size - lo
        img[int(lo) : int(math.ceil(hi)), int(lo) : int(math.ceil(hi))] = _TARGET_AREA

        # Targets: filled while pending, rings once reached.
        reached = set(self._sequence[: self._n_reached])
        radius = self._target_radius * scale
        for i, colour in enumerate(COLOURS):
            cx, cy = to_px(self._tx[i], self._ty[i])
            _draw_disk(img, cx, cy, radius, RENDER_COLOURS[colour])
            if colour in reached:
                _draw_disk(img, cx, cy, 0.55 * radius, _TARGET_AREA)

        # Trail.
        if len(self._trail) > 1:
            pts = np.array([to_px(px, py) for px, py in self._trail])
            _draw_polyline(img, pts, _TRAIL, width=2)

        # Robot with its heading.
        cx, cy = to_px(self._x, self._y)
        body = 0.3 * scale
        nose = np.array([[cx, cy], [cx + 2.2 * body * self._cos, cy - 2.2 * body * self._sin]])
        _draw_polyline(img, nose, _HEADING, width=3)
        _draw_disk(img, cx, cy, body, _ROBOT)  # over the nose's base: only its tip shows

        # Walls.
        img[:3] = _WALL
        img[-3:] = _WALL
        img[:, :3] = _WALL
        img[:, -3:] = _WALL
        return img

    def _show(self, frame: np.ndarray) -> None:
        import matplotlib
        import matplotlib.pyplot as plt

        if self._fig is None or not plt.fignum_exists(self._fig.number):
            self._fig, ax = plt.subplots(figsize=(5, 5))
            ax.set_axis_off()
            self._fig.tight_layout(pad=0)
            self._image_artist = ax.imshow(frame)
        else:
            self._image_artist.set_data(frame)
        if _backend_is_interactive(matplotlib.get_backend()):
            plt.pause(1.0 / self.metadata["render_fps"])
        else:
            # Headless (e.g. Agg): draw the figure so it can be saved, but there is no window.
            self._fig.canvas.draw()
            if not self._warned_headless:
                warnings.warn(
                    f"render_mode='human' with the non-interactive matplotlib backend "
                    f"{matplotlib.get_backend()!r}: frames are drawn but not shown. "
                    "Use render_mode='rgb_array' to record frames.",
                    stacklevel=3,
                )
                self._warned_headless = True

    def close(self) -> None:
        """Close the human-mode window, if any."""
        if self._fig is not None:
            import matplotlib.pyplot as plt

            plt.close(self._fig)
            self._fig = None
            self._image_artist = None
        super().close()


def _backend_is_interactive(backend: str) -> bool:
    try:
        from matplotlib.backends import BackendFilter, backend_registry

        non_interactive = backend_registry.list_builtin(BackendFilter.NON_INTERACTIVE)
    except ImportError:  # matplotlib < 3.9
        non_interactive = ["agg", "cairo", "pdf", "pgf", "ps", "svg", "template"]
    backend = backend.lower()
    return backend not in non_interactive and not backend.startswith("module://matplotlib_inline")


def _draw_disk(img: np.ndarray, cx: float, cy: float, radius: float, colour: tuple[int, int, int]) -> None:
    """Fill the pixels whose centres lie within ``radius`` of ``(cx, cy)`` (column, row)."""
    height, width = img.shape[:2]
    c0, c1 = max(int(cx - radius), 0), min(int(cx + radius) + 2, width)
    r0, r1 = max(int(cy - radius), 0), min(int(cy + radius) + 2, height)
    if c0 >= c1 or r0 >= r1:
        return
    rows, cols = np.ogrid[r0:r1, c0:c1]
    mask = (cols + 0.5 - cx) ** 2 + (rows + 0.5 - cy) ** 2 <= radius * radius
    img[r0:r1, c0:c1][mask] = colour


def _draw_polyline(img: np.ndarray, pts: np.ndarray, colour: tuple[int, int, int], width: int) -> None:
    """Draw line segments through ``pts`` (N x 2, column/row pixels) by dense sampling."""
    p0, p1 = pts[:-1], pts[1:]
    counts = np.maximum(np.ceil(np.abs(p1 - p0).max(axis=1)).astype(np.int64), 1)
    seg = np.repeat(np.arange(len(counts)), counts)
    starts = np.repeat(np.cumsum(counts) - counts, counts)
    t = (np.arange(counts.sum()) - starts) / np.repeat(counts, counts)
    samples = p0[seg] + (p1 - p0)[seg] * t[:, None]
    samples = np.vstack([samples, pts[-1:]])
    cols = np.floor(samples[:, 0]).astype(np.int64)
    rows = np.floor(samples[:, 1]).astype(np.int64)
    height, width_px = img.shape[:2]
    lo = -(width // 2)
    for dr in range(lo, lo + width):
        for dc in range(lo, lo + width):
            r = np.clip(rows + dr, 0, height - 1)
            c = np.clip(cols + dc, 0, width_px - 1)
            img[r, c] = colour
