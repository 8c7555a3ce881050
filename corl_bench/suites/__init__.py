"""Task suites: each module of this package is one suite (`metaworld`, `locomotion` for Ant-dir
and Cheetah-dir); other packages add theirs through the `corl_bench.suites` entry-point group or
`register_suite`. The task registry (`corl_bench.tasks`) is the union of their tasks."""

from __future__ import annotations

import importlib
import logging

from corl_bench.entrypoints import group_entry_points
from corl_bench.naming import unknown_name_error
from corl_bench.suites.base import EPISODE_STEPS, Suite, TaskSpec, bind_suite_lookup, episode_seed

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "corl_bench.suites"
#: This package's own suites, by module: "module:attribute" of a `Suite` instance.
BUILTIN = ("corl_bench.suites.metaworld:SUITE", "corl_bench.suites.locomotion:ANT_DIR",
           "corl_bench.suites.locomotion:CHEETAH_DIR")

_SUITES: dict[str, Suite] = {}
_LOADED = False
_GENERATION = 0  # bumped by every registration, so the task registry knows to rebuild


def register_suite(suite: Suite, *, replace: bool = False) -> Suite:
    """Add `suite` to the registry (its tasks become known to `corl_bench.tasks` on next lookup)."""
    _load()
    if suite.name in _SUITES and not replace:
        raise ValueError(f"suite {suite.name!r} is already registered; pass replace=True to override it")
    global _GENERATION
    _SUITES[suite.name] = suite
    _GENERATION += 1
    return suite


def generation() -> int:
    """A counter that changes whenever a suite is registered."""
    return _GENERATION


def _load() -> None:
    global _LOADED
    if _LOADED:
        return
    _LOADED = True
    for target in BUILTIN:
        module, _, attr = target.partition(":")
        suite = getattr(importlib.import_module(module), attr)
        _SUITES[suite.name] = suite
    for ep in group_entry_points(ENTRY_POINT_GROUP):
        try:
            suite = ep.load()
        except Exception as exc:  # a broken plugin must not break the built-in suites
            log.warning("could not load suite plugin %r (%s): %s", ep.name, ep.value, exc)
            continue
        _SUITES.setdefault(suite.name, suite)


def list_suites() -> list[str]:
    """Names of the registered suites, built-in ones first."""
    _load()
    return list(_SUITES)


def get_suite(name: str) -> Suite:
    """The registered suite `name`; an unknown name suggests close ones."""
    _load()
    if name not in _SUITES:
        raise unknown_name_error("suite", name, list(_SUITES))
    return _SUITES[name]


bind_suite_lookup(get_suite)  # how every TaskSpec finds its suite, without importing this module back

__all__ = ["EPISODE_STEPS", "ENTRY_POINT_GROUP", "Suite", "TaskSpec", "episode_seed", "generation", "get_suite",
           "list_suites", "register_suite"]
