"""Run the benchmarks: ``python -m wirebonder_ff.benchmarks SUBCOMMAND ...``."""

from wirebonder_ff.benchmarks.cli import main

raise SystemExit(main())
