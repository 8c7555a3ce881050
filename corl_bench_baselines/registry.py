"""The baselines' registry entries, published through the `corl_bench.algorithms` entry points.

Each name below is declared in `pyproject.toml`; targets are import paths so that listing the
registry does not import torch.
"""

from __future__ import annotations

from corl_bench.algorithms import AlgorithmSpec

_P = "corl_bench_baselines"

FINETUNE = AlgorithmSpec("finetune", f"{_P}.bc:Finetune", {},
                         "BC trained on each task in turn, nothing against forgetting")
MULTITASK = AlgorithmSpec("multitask", f"{_P}.bc:Multitask", {}, "BC trained on all tasks at once (upper bound)")
L2 = AlgorithmSpec("l2", f"{_P}.regularizers:L2", {}, "BC + L2 pull towards the previous tasks' parameters")
EWC = AlgorithmSpec("ewc", f"{_P}.regularizers:EWC", {}, "BC + elastic weight consolidation (diagonal Fisher)")
MAS = AlgorithmSpec("mas", f"{_P}.regularizers:MAS", {}, "BC + memory aware synapses (output-norm sensitivity)")
VCL = AlgorithmSpec("vcl", f"{_P}.vcl:VCL", {}, "Variational continual learning (mean-field Gaussian BC)")
PACKNET = AlgorithmSpec("packnet", f"{_P}.packnet:PackNet", {},
                        "Iterative magnitude pruning, one weight share per task")
AGEM = AlgorithmSpec("agem", f"{_P}.agem:AGEM", {}, "Averaged gradient episodic memory")
IL_REHEARSAL = AlgorithmSpec("il-rehearsal", f"{_P}.rehearsal:ILRehearsal", {},
                             "BC with CoD's rehearsal buffer and schedule")
DGR = AlgorithmSpec("dgr", f"{_P}.generative:DGR", {}, "Deep generative replay (diffusion over states)")
TDGR = AlgorithmSpec("tdgr", f"{_P}.generative:TDGR", {}, "Trajectory-based deep generative replay")
CRIL = AlgorithmSpec("cril", f"{_P}.generative:CRIL", {},
                     "Continual RL via generated start states and learned dynamics")
