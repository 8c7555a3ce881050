"""Named data versions: the same tasks collected at different sizes or with different experts,
kept side by side so that results trained on one are never read as results of the other.

- `small` (the default cache, `$CORL_BENCH_HOME/datasets`): the committed cards under
  `data_cards/`, 50 episodes per dataset, Meta-World's own scripted experts. Every result published
  before the paper-size data existed trained on it.
- `paper` (`$CORL_BENCH_HOME/versions/paper/datasets`): the paper's sizes (5,000 expert episodes per
  Meta-World task, 2,000 medium), collected with corl-bench's corrected scripted experts where
  Meta-World's succeed on fewer than 90 % of episodes (push-back, stick-pull, box-close,
  peg-insert-side), Meta-World's elsewhere; cards under `data_cards/paper/`.

A run records its data version (`config.json`'s `run_config.data_version`), and `corl-report`
keeps the versions' rows apart.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from corl_bench.data.cache import home
from corl_bench.naming import unknown_name_error

DEFAULT_VERSION = "small"


@dataclass(frozen=True)
class DataVersion:
    """One named data version: where its files live and how its datasets are collected."""

    name: str
    description: str
    subdir: str  # under $CORL_BENCH_HOME
    cards: str  # the committed cards' folder, relative to the repository root
    scripted_expert: str  # corl-collect --scripted-expert
    episodes: int | None  # corl-collect --episodes (None: the paper's counts per quality)

    def root(self) -> Path:
        """The datasets root of this version in the cache."""
        return home() / self.subdir


DATA_VERSIONS: dict[str, DataVersion] = {
    "small": DataVersion("small", "50 episodes per dataset, Meta-World's scripted experts (the first cards)",
                         "datasets", "data_cards", "metaworld", 50),
    "paper": DataVersion("paper", "the paper's sizes (5,000 expert / 2,000 medium episodes per Meta-World task), "
                                  "corrected scripted experts where Meta-World's succeed below 0.9",
                         os.path.join("versions", "paper", "datasets"), os.path.join("data_cards", "paper"),
                         "corrected", None),
}


def get_data_version(name: str) -> DataVersion:
    """The data version called `name`; an unknown name raises with close matches."""
    try:
        return DATA_VERSIONS[name]
    except KeyError:
        raise unknown_name_error("data version", name, DATA_VERSIONS) from None


def version_root(name: str | None, root: str | os.PathLike | None = None) -> str | None:
    """The datasets root a command uses: the version's, an explicit `root`, or None (the default
    cache). Both at once is refused: a run would record a version its data may not be."""
    if name is None:
        return None if root is None else str(root)
    if root is not None:
        raise ValueError(f"--data-version {name} chooses the datasets directory itself; drop the explicit "
                         f"directory ({root}) or the --data-version")
    return str(get_data_version(name).root())
