"""Entry points of a group over every installed distribution.

`importlib.metadata.entry_points(group=...)` keeps only the first distribution of each name on
the path, so a stale `*.egg-info` of this project left in a source tree (the current directory
comes first on `sys.path`) hides the installed metadata and its entry points with it: every
algorithm vanishes from the registry. This reads them all and keeps the first entry point of
each name.
"""

from __future__ import annotations

from importlib.metadata import EntryPoint, distributions


def group_entry_points(group: str) -> list[EntryPoint]:
    """Every entry point of `group` in every distribution found, the first of each name kept."""
    seen: dict[str, EntryPoint] = {}
    for dist in distributions():
        for ep in dist.entry_points:
            if ep.group == group and ep.name not in seen:
                seen[ep.name] = ep
    return list(seen.values())
