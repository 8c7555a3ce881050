"""IL-rehearsal: behaviour cloning with the Continual Diffuser's experience rehearsal.

Paper: Hu et al., "Continual Diffuser (CoD): Mastering Continual Offline Reinforcement Learning
with Experience Rehearsal" (2024), where IL-rehearsal is the imitation-learning baseline that
shares CoD's rehearsal buffer. Reference implementation of the rehearsal: the authors' code,
github.com/JF-Hu/Continual_Diffuser; of the BC learner: t-DGR (see `bc.py`).

This is the BC learner with the learner core's rehearsal plugin (`corl_bench.rehearsal.
RehearsalPlugin`), the very plugin `cod` runs on the planner: after task i a fraction xi of its
episodes is kept; while training task j > 0, every upsilon-th step draws its whole batch from the
kept episodes of one previous task, chosen uniformly. The rehearsal rows carry that task's index,
hence its condition and its normalizer (`TaskNormalizers`, fitted on the task's full dataset when
it was trained). Defaults are the paper's: upsilon = 2, xi = 10%, episodes drawn at random.

Deliberate deviations: none from the paper's description; the authors' code ships upsilon = 14
and xi = 1% taken from the tail of the episode list (`rehearsal_where="tail"` selects that).
"""

from __future__ import annotations

from dataclasses import dataclass

from corl_bench.rehearsal import RehearsalConfig, RehearsalPlugin

from .bc import BCConfig, BCLearner


@dataclass(frozen=True)
class ILRehearsalConfig(RehearsalConfig, BCConfig):
    """The BC learner's fields, then the rehearsal plugin's (upsilon, xi, which episodes)."""


class ILRehearsal(BCLearner):
    """BC with CoD's rehearsal plugin."""

    Config = ILRehearsalConfig
    plugins = (RehearsalPlugin,)
    composable = True
