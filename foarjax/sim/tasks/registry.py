"""Task registry: ``make(name, **config_overrides)`` for wipe, wipe_general, peel, chop and the tasks a user
adds with ``register_task``; ``task_names()`` lists them all (the trainer's config resolver checks against it)."""

from __future__ import annotations

import importlib
from typing import Callable

# name -> "module:factory"; factories take config field overrides as keywords
_FACTORIES: dict[str, str] = {
    "wipe": "foarjax.sim.tasks.wipe:make_wipe",
    "wipe_general": "foarjax.sim.tasks.wipe:make_wipe_general",
    "peel": "foarjax.sim.tasks.peel:make_peel",
    "chop": "foarjax.sim.tasks.chop:make_chop",
}
TASK_NAMES = tuple(_FACTORIES)  # the built-in tasks; ``task_names()`` adds the registered ones


def register_task(name: str, factory: str | Callable) -> None:
    """Add a task factory (a callable or a "module:function" path) under ``name``.

    ``make(name)`` then builds it, and the trainer's config resolver (``foarjax.training.loop.resolve_configs``)
    and the demonstrations' request accept it in this process: a script that registers its task and then
    calls ``foarjax.train.main(["--task", name])`` trains on it. Demonstrations need an expert for the task
    the factory builds (by its ``Task.name``, see ``foarjax.sim.experts.register_expert``).
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"register_task: the name must be a non-empty string, got {name!r}")
    if not (callable(factory) or (isinstance(factory, str) and factory.count(":") == 1)):
        raise ValueError(f"register_task({name!r}): the factory must be a callable or a 'module:function' path, "
                         f"got {factory!r}")
    _FACTORIES[name] = factory


def task_names() -> tuple[str, ...]:
    """Every task ``make`` builds: the built-in ones, then those added by ``register_task``."""
    return tuple(_FACTORIES)


def check_task_name(name: str) -> str:
    """``name`` if ``make`` knows it; ValueError listing the known tasks otherwise."""
    if name not in _FACTORIES:
        raise ValueError(f"unknown task {name!r}; known: {list(_FACTORIES)}")
    return name


def make(name: str, **config_overrides):
    """Build the task ``name`` with its default config, fields replaced by ``config_overrides``."""
    factory = _FACTORIES[check_task_name(name)]
    if isinstance(factory, str):
        module, fn = factory.split(":")
        factory = getattr(importlib.import_module(module), fn)
    return factory(**config_overrides)


def replace_config(cfg, overrides: dict):
    """``dataclasses.replace`` with a ValueError naming unknown fields (usually a typo)."""
    import dataclasses

    names = {f.name for f in dataclasses.fields(cfg)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown {type(cfg).__name__} field(s) {unknown}; known: {sorted(names)}")
    return dataclasses.replace(cfg, **overrides)
