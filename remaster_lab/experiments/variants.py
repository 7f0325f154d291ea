"""
The paper's variants of the consecutive relearning experiment, each a named set of arguments to the
same runner (never a fork of the code): ReMASTER constructor arguments, policy arguments, which
protocol phases run, and per-phase hooks.

``VARIANTS`` lists them in a fixed order (the plot's colours follow it); ``docs/experiments.md`` has
the table with the paper's figure or table of each.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from sb3_remaster.remaster import ReMASTER


def low_level_parameters(policy: Any) -> list[str]:
    """
    The parameters that the low-level freeze ("LF", the authors' code's ``--lowstop3``) holds fixed:
    the lowest level's own (its input weights, recurrence and bias, ``RecurrentCore.level_parameter_names``;
    for the MTSRNN W_yu, W11 and b_u1), the policy head (the low level's) and the low value head.
    The connections between the levels (W12, W21), the higher levels and their value heads keep learning.

    :param policy: A ReMASTER policy whose core has at least two levels.
    """
    core = policy.core
    if core.n_levels < 2:
        raise ValueError(
            f"the low-level freeze needs a core with two or more levels (got {type(core).__name__} with "
            f"{core.n_levels} level(s)); the LSTM has no separate low level"
        )
    heads = ("action_head.weight", "action_head.bias", "value_heads.0.weight", "value_heads.0.bias")
    return [f"core.{name}" for name in core.level_parameter_names(0)] + list(heads)


def freeze_low_level(model: ReMASTER) -> list[str]:
    """
    Freeze the low level as the original's ``--lowstop3``: switch ``requires_grad`` off on
    ``low_level_parameters``. ReMASTER steps only the parameters with ``requires_grad``
    (``ReMASTERPolicy.trainable_parameters``), so these keep their values bit for bit while the rest
    learn; their RMSProp statistics stay as they were (the original kept updating them, then wrote
    the old values back, which has the same effect on the weights). ``requires_grad`` is not saved
    with a model, so the runner applies this again when it resumes the phase.

    :param model: A ReMASTER model whose core has at least two levels.
    :return: The names of the frozen parameters.
    """
    names = low_level_parameters(model.policy)
    parameters = dict(model.policy.named_parameters())
    for name in names:
        parameters[name].requires_grad_(False)
    return names


#: Hooks a variant can ask for in a phase, by name (names keep a variant JSON-serialisable).
#: A hook runs whenever its phase starts or resumes, so it must be idempotent.
PHASE_HOOKS: dict[str, Callable[[ReMASTER], Any]] = {"freeze_low_level": freeze_low_level}


class _ReadOnlyDict(dict):
    """A dict that refuses changes but pickles (sweep jobs carry variants to other processes)."""

    def _read_only(self, *args: Any, **kwargs: Any) -> Any:
        raise TypeError("a variant's settings are read-only: make a new Variant (dataclasses.replace)")

    __setitem__ = __delitem__ = __ior__ = _read_only  # type: ignore[assignment]
    clear = pop = popitem = setdefault = update = _read_only  # type: ignore[assignment]

    def __reduce__(self) -> tuple[Any, ...]:
        return (_ReadOnlyDict, (dict(self),))

    def __hash__(self) -> int:  # type: ignore[override]
        return hash(json.dumps(self, sort_keys=True, default=repr))


def _frozen(mapping: Mapping[str, Any] | None) -> Mapping[str, Any]:
    return _ReadOnlyDict(mapping or {})


@dataclass(frozen=True)
class Variant:
    """
    A named experiment setting.

    :param name: Command-line name, e.g. ``"remaster-det"``.
    :param label: Name in the paper and in plot legends, e.g. ``"ReMASTER-det."``.
    :param description: One line on what differs from ``remaster``.
    :param paper: The paper's figures and tables it belongs to.
    :param model_kwargs: ReMASTER constructor arguments (over its defaults, which are the paper's).
    :param policy_kwargs: Policy arguments (``rnn_type``, ``level_sizes``, ``timescales``, ``noise_std``).
    :param phases: Protocol phases (1-based) this variant runs; ``None`` runs them all. A variant
        that starts at a later phase starts from fresh weights (``control``).
    :param hooks: ``(phase, hook name)`` pairs from ``PHASE_HOOKS``, applied when the phase starts
        and whenever it resumes, after the phase's reset.
    :param plot_phases: Phases in which ``plot`` draws this variant (``None``: all it ran). The LF
        variants repeat their base variant's phases 1 and 2, so they are drawn in phase 3 only.
    """

    name: str
    label: str
    description: str
    paper: str
    model_kwargs: Mapping[str, Any] = field(default_factory=dict)
    policy_kwargs: Mapping[str, Any] = field(default_factory=dict)
    phases: tuple[int, ...] | None = None
    hooks: tuple[tuple[int, str], ...] = ()
    plot_phases: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "model_kwargs", _frozen(self.model_kwargs))
        object.__setattr__(self, "policy_kwargs", _frozen(self.policy_kwargs))
        for phase, hook in self.hooks:
            if hook not in PHASE_HOOKS:
                raise ValueError(
                    f"variant {self.name!r}: unknown hook {hook!r} (known: {sorted(PHASE_HOOKS)})"
                )
            if self.phases is not None and phase not in self.phases:
                raise ValueError(
                    f"variant {self.name!r}: hook {hook!r} is for phase {phase}, which it does not run"
                )

    def hooks_for(self, phase: int) -> list[str]:
        return [hook for hook_phase, hook in self.hooks if hook_phase == phase]

    def runs_phase(self, phase: int) -> bool:
        return self.phases is None or phase in self.phases

    def plots_phase(self, phase: int) -> bool:
        return self.runs_phase(phase) and (self.plot_phases is None or phase in self.plot_phases)

    def to_dict(self) -> dict[str, Any]:
        """The settings as plain JSON-compatible data (what a run's ``config.json`` records)."""
        return json.loads(
            json.dumps(
                {
                    "name": self.name,
                    "model_kwargs": dict(self.model_kwargs),
                    "policy_kwargs": dict(self.policy_kwargs),
                    "phases": None if self.phases is None else list(self.phases),
                    "hooks": [list(hook) for hook in self.hooks],
                }
            )
        )

    def arguments(self) -> str:
        """The arguments it sets, as text (for listings and the docs)."""
        parts = [f"{key}={value!r}" for key, value in self.model_kwargs.items()]
        parts += [f"policy.{key}={value!r}" for key, value in self.policy_kwargs.items()]
        if self.phases is not None:
            parts.append(
                ("phase " if len(self.phases) == 1 else "phases ")
                + ",".join(str(p) for p in self.phases)
                + " only, from fresh weights"
            )
        parts += [f"{hook} in phase {phase}" for phase, hook in self.hooks]
        return "; ".join(parts) if parts else "(the defaults: the paper's settings)"


_LF = (
    "low-level weights frozen in phase 3 (W_yu, W11, b_u1, policy head, low value head;"
    " W12, W21 and the high level learn)"
)

_VARIANT_LIST = [
    Variant(
        "remaster",
        "ReMASTER",
        (
            "the paper's model: 2-level MTSRNN (100, 50), tau (2, 8), gamma (0.92, 0.98),"
            " neuronal noise 0.2 on both levels"
        ),
        "Fig. 2b, Fig. 4b-d, Table 1; reference in Fig. 6, A4, A5",
    ),
    Variant(
        "remaster-det",
        "ReMASTER-det.",
        "no neuronal noise (only the action noise explores)",
        "Fig. 4b-d, Table 1",
        policy_kwargs={"noise_std": 0.0},
    ),
    Variant(
        "remaster-single-v",
        "ReMASTER-single V",
        "the high-level value function is not learned (the original's --singlev)",
        "Fig. 2b, Fig. 4b-d, Table 1",
        model_kwargs={"single_value": True},
    ),
    Variant(
        "lstm",
        "LSTM",
        "one-layer LSTM of 75 cells instead of the MTSRNN, one critic with gamma 0.96",
        "Fig. 4b-e, Table 1",
        policy_kwargs={"rnn_type": "lstm"},
    ),
    Variant(
        "remaster-high-det",
        "ReMASTER-high-det.",
        "no neuronal noise on the high level",
        "Fig. A5",
        policy_kwargs={"noise_std": (0.2, 0.0)},
    ),
    Variant(
        "remaster-low-det",
        "ReMASTER-low-det.",
        "no neuronal noise on the low level",
        "Fig. A5",
        policy_kwargs={"noise_std": (0.0, 0.2)},
    ),
    Variant(
        "remaster-lf",
        "ReMASTER (LF)",
        "ReMASTER with the " + _LF,
        "Fig. 4e",
        hooks=((3, "freeze_low_level"),),
        plot_phases=(3,),
    ),
    Variant(
        "remaster-single-v-lf",
        "ReMASTER-single V (LF)",
        "ReMASTER-single V with the " + _LF,
        "Fig. 4e",
        model_kwargs={"single_value": True},
        hooks=((3, "freeze_low_level"),),
        plot_phases=(3,),
    ),
    Variant(
        "remaster-det-lf",
        "ReMASTER-det. (LF)",
        "ReMASTER-det. with the " + _LF,
        "Fig. 4e",
        policy_kwargs={"noise_std": 0.0},
        hooks=((3, "freeze_low_level"),),
        plot_phases=(3,),
    ),
    Variant(
        "control",
        "Control (fresh weights)",
        "the phase-3 task (BGR, noise decay 1/750) from freshly initialised weights",
        "Fig. A4",
        phases=(3,),
    ),
    Variant(
        "swap-gamma",
        "Swapped gamma",
        "the levels' discounts exchanged: tau (2, 8), gamma (0.98, 0.92)",
        "Fig. 6",
        model_kwargs={"gamma": (0.98, 0.92)},
    ),
    Variant(
        "swap-tau",
        "Swapped tau",
        "the levels' timescales exchanged: tau (8, 2), gamma (0.92, 0.98)",
        "Fig. 6",
        model_kwargs={"gamma": (0.92, 0.98)},
        policy_kwargs={"timescales": (8.0, 2.0)},
    ),
    Variant(
        "medium",
        "Medium tau and gamma",
        (
            "both levels at the middle timescale: tau (4, 4), gamma (0.96, 0.96),"
            " the geometric means (as the LSTM's gamma)"
        ),
        "Fig. 6",
        model_kwargs={"gamma": (0.96, 0.96)},
        policy_kwargs={"timescales": (4.0, 4.0)},
    ),
]

#: All variants by name, in display order.
VARIANTS: dict[str, Variant] = {variant.name: variant for variant in _VARIANT_LIST}


def get_variant(name: str | Variant) -> Variant:
    """The variant called ``name`` (a ``Variant`` is returned as it is)."""
    if isinstance(name, Variant):
        return name
    try:
        return VARIANTS[name]
    except KeyError:
        raise ValueError(f"unknown variant {name!r}; known: {', '.join(VARIANTS)}") from None


def register_variant(variant: Variant, replace: bool = False) -> Variant:
    """Add a variant of your own (Python API; it then works with ``run_experiment`` and ``plot``)."""
    if variant.name in VARIANTS and not replace:
        raise ValueError(f"a variant called {variant.name!r} exists; pass replace=True to replace it")
    VARIANTS[variant.name] = variant
    return variant
