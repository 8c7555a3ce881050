"""The baselines' registry entries, published through the entry points of `pyproject.toml`.

Learners are `corl_bench.algorithms` entry points naming the specs below; continual-learning
methods are `corl_bench.plugins` entry points naming their plugin classes directly (each runs on
`finetune`, the BC learner, when named alone), except IL-rehearsal, which is CoD's rehearsal plugin
(`cod.rehearsal.RehearsalPlugin`) on the BC learner and so is named by the spec below, by its
import path only (the two packages do not import each other). Targets are import paths, so that
listing the registry does not import torch.
"""

from __future__ import annotations

from corl_bench.algorithms import AlgorithmSpec, PluginSpec

_P = "corl_bench_baselines"

FINETUNE = AlgorithmSpec("finetune", f"{_P}.bc:BCLearner", {},
                         "BC trained on each task in turn, nothing against forgetting")
MULTITASK = AlgorithmSpec("multitask", f"{_P}.bc:Multitask", {}, "BC trained on all tasks at once (upper bound)")
VCL = AlgorithmSpec("vcl", f"{_P}.vcl:VCL", {}, "Variational continual learning (mean-field Gaussian BC)")
IL_REHEARSAL = PluginSpec("il-rehearsal", "cod.rehearsal:RehearsalPlugin", FINETUNE.name,
                          "BC with CoD's rehearsal buffer and schedule (Hu et al. 2024's IL-rehearsal)")
