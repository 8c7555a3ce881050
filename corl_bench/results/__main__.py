"""`python -m corl_bench.results`: the same as `corl-report`."""

from corl_bench.results.cli import main

raise SystemExit(main())
