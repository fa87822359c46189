"""The effect registry: what each effect needs before it and what it makes.

An effect is ``apply(seq, cfg, rng) -> None`` that changes only what it names in ``seq``.
The runner calls ``REGISTRY[name].apply`` for the names a scene lists, in order, and no
other; ``plan`` checks the order before anything renders.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass, field, make_dataclass
from typing import Any, Callable

import numpy as np

from ..errors import SimConfigError

# What an effect may need: "image", "mask", "depth" (made by earlier effects) and "poses"
# (present when the scene writes its cameras, scene.cameras = given).


@dataclass(frozen=True)
class Effect:
    name: str
    apply: Callable[..., None]  # (seq: Sequence, cfg: config instance, rng: Generator)
    config: type  # dataclass of the effect's options: scene.params.<name>
    needs: frozenset[str]
    makes: frozenset[str]
    first: bool = False  # changes the rays every other effect renders: must be listed first


REGISTRY: dict[str, Effect] = {}


def register(name: str, config: type, needs=(), makes=(), first: bool = False):
    def add(fn):
        REGISTRY[name] = Effect(name, fn, config, frozenset(needs), frozenset(makes), first)
        return fn

    return add


def effect_rng(seed: int, name: str) -> np.random.Generator:
    """Each effect's own stream: listing another effect does not change this one's draws."""
    return np.random.default_rng([int(seed), zlib.crc32(name.encode())])


def params_schema() -> type:
    """A dataclass with every registered effect's options as a field: the type of
    ``scene.params``, so ``scene.params.<effect>.<option>=...`` overrides are checked."""
    return make_dataclass("EffectParams", [(name, e.config, field(default_factory=e.config))
                                           for name, e in sorted(REGISTRY.items())])


def plan(scene) -> list[tuple[str, Any]]:
    """The scene's effects (``SceneConfig``) with their options, checked for names, order
    and needs."""
    unknown = sorted(set(scene.effects) - set(REGISTRY))
    if unknown:
        raise SimConfigError(f"scene.effects: unknown effect {unknown[0]!r} (known: {', '.join(sorted(REGISTRY))})")
    if len(set(scene.effects)) != len(scene.effects):
        raise SimConfigError(f"scene.effects lists an effect twice: {list(scene.effects)}")
    have = {"poses"} if scene.cameras == "given" else set()
    steps = []
    for k, name in enumerate(scene.effects):
        effect = REGISTRY[name]
        if effect.first and k > 0:
            raise SimConfigError(f"scene.effects: {name!r} must come first (it changes the rays that "
                                 f"{scene.effects[0]!r} renders)")
        missing = sorted(effect.needs - have)
        if missing:
            hint = " (it needs scene.cameras=given)" if missing[0] == "poses" else ""
            raise SimConfigError(f"scene.effects: {name!r} needs {missing[0]!r}, which no effect before it makes{hint}")
        have |= effect.makes
        steps.append((name, getattr(scene.params, name)))
    return steps
