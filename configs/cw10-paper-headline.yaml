# The leaderboard's headline runs: every method on Continual World's cw10 at the cpu protocol,
# on the paper data version, three seeds each.
#   corl-run --config configs/cw10-paper-headline.yaml --print     # the runs, nothing is run
#   corl-run --config configs/cw10-paper-headline.yaml --jobs 2    # run (or resume) them all
# Options given beside --config override the file's (e.g. --seeds 0 for one seed).
description: cw10 headline runs of the leaderboard (cpu protocol, paper data, seeds 0-2)
stream: cw10
data-version: paper
preset: cpu
algorithms:
  - cod
  - cod-norehearsal
  - il-rehearsal
  - packnet
  - multitask
  - finetune
  - der
  - agem
  - si
  - ewc
  - l2
  - vcl
  - dgr
  - tdgr
  - cril
seeds: [0, 1, 2]
# set: {lr: 0.001}            # --set overrides, applied to every algorithm that has the field
