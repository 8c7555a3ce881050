"""CoD's registry entries (the agent, its variants, and the two planners built on it), published
through the `corl_bench.algorithms` entry points declared in `pyproject.toml`. Variants that only
set fields are overrides of `cod`; those that train differently are subclasses (`cod/variants.py`,
`cod/planners.py`)."""

from __future__ import annotations

from corl_bench.algorithms import AlgorithmSpec

_T = "cod.agent:CoD"

COD = AlgorithmSpec("cod", _T, {}, "Continual Diffuser with experience rehearsal")
COD_NOREHEARSAL = AlgorithmSpec("cod-norehearsal", _T, {"rehearsal": False},
                                "Diffuser trained sequentially (CoD w/o rehearsal)")
COD_MULTITASK = AlgorithmSpec("cod-multitask", "cod.variants:CoDMultitask", {},
                              "CoD trained on all tasks at once (upper bound)")
COD_LORA = AlgorithmSpec("cod-lora", "cod.variants:CoDLoRA", {},
                         "CoD base frozen after task 0, per-task LoRA adapters")
COD_RCR = AlgorithmSpec("cod-rcr", _T, {"condition": "return"},
                        "CoD with a return condition instead of the task condition")
DD_NOREHEARSAL = AlgorithmSpec("dd-norehearsal", "cod.planners:DecisionDiffuser", {},
                               "Decision Diffuser trained sequentially")
MTDIFF = AlgorithmSpec("mtdiff", "cod.planners:MTDiff", {}, "Multi-task diffusion planner with task prompts")
