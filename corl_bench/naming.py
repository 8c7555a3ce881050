"""Name lookup helpers: unknown names raise errors that suggest the closest known ones."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class UnknownNameError(KeyError):
    """A name that is not registered; the message lists the closest matches."""

    def __str__(self) -> str:  # KeyError quotes its message; show it plainly
        return str(self.args[0])


def edit_distance(a: str, b: str) -> int:
    """Levenshtein distance (insertions, deletions, substitutions), for ranking suggestions."""
    prev = list(range(len(b) + 1))
    for i, ca in enumerate(a, 1):
        cur = [i]
        for j, cb in enumerate(b, 1):
            cur.append(min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + (ca != cb)))
        prev = cur
    return prev[-1]


def close_matches(name: str, known: Iterable[str], n: int = 5) -> list[str]:
    """Up to `n` known names close to `name`: difflib's candidates, ranked by edit distance first
    (case-insensitive), so that `ant-dir-1O` suggests `ant-dir-10` ahead of the many names that
    difflib scores the same."""
    known = list(known)
    low = name.lower()
    by_lower = {k.lower(): k for k in known}
    cands = difflib.get_close_matches(low, list(by_lower), n=max(len(known), 1), cutoff=0.5)
    ranked = sorted(cands, key=lambda k: (edit_distance(low, k),
                                          -difflib.SequenceMatcher(None, low, k).ratio(), k))
    return [by_lower[k] for k in ranked[:n]]


def unknown_name_error(kind: str, name: str, known: Iterable[str]) -> UnknownNameError:
    """Build the error for an unknown `name` of `kind`, suggesting up to five close matches."""
    known = list(known)
    close = close_matches(name, known)
    if not close:
        close = [k for k in known if name.split("-")[0] in k][:5]
    if close:
        hint = f" Did you mean: {', '.join(close)}?"
    elif len(known) <= 12:
        hint = f" Known: {', '.join(known)}."
    else:
        hint = ""
    return UnknownNameError(f"unknown {kind} {name!r}.{hint}")
