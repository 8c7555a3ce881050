"""Entry points of a group over every installed distribution.

`importlib.metadata.entry_points(group=...)` keeps only the first distribution of each name on
the path, so a stale `*.egg-info` of this project left in a source tree (the current directory
comes first on `sys.path`) hides the installed metadata and its entry points with it: every
algorithm vanishes from the registry. This reads them all, the installed distributions first,
and keeps the first entry point of each name.
"""

from __future__ import annotations

from importlib.metadata import Distribution, EntryPoint, distributions


def _installed_first(dist: Distribution) -> bool:
    """False (sorts first) for a distribution an installer wrote (its metadata names the installer),
    True for build leftovers such as a source tree's `*.egg-info`."""
    return dist.read_text("INSTALLER") is None


def group_entry_points(group: str) -> list[EntryPoint]:
    """Every entry point of `group` in every distribution found, the first of each name kept, the
    installed distributions' before build leftovers (a stale egg-info never shadows an entry point)."""
    seen: dict[str, EntryPoint] = {}
    for dist in sorted(distributions(), key=_installed_first):
        for ep in dist.entry_points:
            if ep.group == group and ep.name not in seen:
                seen[ep.name] = ep
    return list(seen.values())
