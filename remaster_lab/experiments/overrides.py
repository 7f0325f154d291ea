"""
Overrides of a variant's arguments: the ``--set KEY=VALUE`` syntax (``parse_override``) and how the
keys map onto the model's, the policy's and the env's arguments (``resolve_settings``).
"""

from __future__ import annotations

import argparse
import ast
import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from remaster_lab.experiments.variants import VARIANTS, Variant
from sb3_remaster.remaster import ReMASTER, ReMASTERPolicy

#: ReMASTER arguments the runner sets itself (the protocol owns the noise decays).
RESERVED_MODEL_KEYS = frozenset(
    {
        "policy",
        "env",
        "seed",
        "device",
        "verbose",
        "tensorboard_log",
        "policy_kwargs",
        "_init_setup_model",
        "action_noise_decay",
        "neuronal_noise_decay",
    }
)
#: The policy the runner builds (``"MtsrnnPolicy"``, its ``rnn_type`` picks the core).
POLICY_NAME = "MtsrnnPolicy"


def _parameter_names(function: Callable[..., Any], skip: set[str]) -> frozenset[str]:
    parameters = inspect.signature(function).parameters.values()
    return frozenset(
        p.name for p in parameters if p.name not in skip and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
    )


def _accepts_more(function: Callable[..., Any]) -> bool:
    return any(p.kind is p.VAR_KEYWORD for p in inspect.signature(function).parameters.values())


def model_keys(model_class: type[ReMASTER] = ReMASTER) -> frozenset[str]:
    """The arguments of ``model_class`` an override may set (with those of the base classes its
    ``__init__`` passes ``**kwargs`` on to)."""
    names: set[str] = set()
    for cls in model_class.__mro__:
        init = cls.__dict__.get("__init__")
        if init is None:
            continue
        names |= _parameter_names(init, {"self"})
        if not _accepts_more(init):
            break
    return frozenset(names) - RESERVED_MODEL_KEYS


def policy_keys(model_class: type[ReMASTER] = ReMASTER) -> frozenset[str]:
    """The arguments of the policy the runner builds for ``model_class`` an override may set."""
    policy_class = model_class.policy_aliases.get(POLICY_NAME, ReMASTERPolicy)
    skip = {"self", "observation_space", "action_space", "lr_schedule"}
    return _parameter_names(policy_class.__init__, skip)


MODEL_KEYS = model_keys()
POLICY_KEYS = policy_keys()


def parse_override(text: str) -> tuple[str, Any]:
    """``KEY=VALUE``; VALUE is a Python literal (``[20, 10]``, ``0.5``, ``True``, ``inf``), else a string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--set takes KEY=VALUE, got {text!r}")
    raw = raw.strip()
    try:
        value: Any = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        try:
            value = float(raw)  # inf, nan
        except ValueError:
            value = raw
    return key, value


@dataclass(frozen=True)
class Settings:
    """The arguments of one run: the model's, the policy's and the env's (besides ``sequence``)."""

    model_kwargs: dict[str, Any]
    policy_kwargs: dict[str, Any]
    env_kwargs: dict[str, Any]
    applied_overrides: dict[str, Any]


def resolve_settings(
    variant: Variant, overrides: Mapping[str, Any] | None = None, model_class: type[ReMASTER] = ReMASTER
) -> Settings:
    """
    A variant's arguments with ``overrides`` on top.

    Override keys: ``name`` for an argument of the model (``buffer_size``, ``learning_starts``, ...;
    those of ``model_class``), ``policy.name`` for a policy argument (``policy.level_sizes``),
    ``env.name`` for an env argument (``env.obs_scale``, ``env.max_episode_steps``).
    ``VARIANT:key`` applies to that variant only (and wins over the unscoped key), e.g.
    ``lstm:policy.level_sizes``.
    """
    allowed_model, allowed_policy = model_keys(model_class), policy_keys(model_class)
    model_kwargs = dict(variant.model_kwargs)
    policy_kwargs = dict(variant.policy_kwargs)
    env_kwargs: dict[str, Any] = {}
    applied: dict[str, Any] = {}
    unscoped: list[tuple[str, str, Any]] = []  # (scope, name, value)
    scoped: list[tuple[str, str, Any]] = []
    for key, value in (overrides or {}).items():
        scope, _, name = str(key).rpartition(":")
        if scope and scope not in VARIANTS and scope != variant.name:
            raise ValueError(f"override {key!r}: unknown variant {scope!r}")
        (scoped if scope else unscoped).append((scope, name, value))
    for scope, name, value in unscoped + scoped:
        if scope and scope != variant.name:
            continue
        if name.startswith("policy."):
            target, short = policy_kwargs, name[len("policy.") :]
            if short not in allowed_policy:
                known = ", ".join(sorted(allowed_policy))
                raise ValueError(f"override {name!r}: the policy has no argument {short!r} ({known})")
        elif name.startswith("env."):
            target, short = env_kwargs, name[len("env.") :]
            if short in ("sequence", "id") or not short:
                raise ValueError(f"override {name!r}: the protocol sets the env's sequence (use --sequences)")
        else:
            target, short = model_kwargs, name
            if short in RESERVED_MODEL_KEYS:
                hint = "--decay-episodes" if "decay" in short else "the runner's own options"
                raise ValueError(f"override {name!r}: the runner sets {short!r} (use {hint})")
            if short not in allowed_model:
                raise ValueError(f"override {name!r}: {model_class.__name__} has no argument {short!r}")
        target[short] = value
        applied[name] = value
    return Settings(model_kwargs, policy_kwargs, env_kwargs, applied)
