"""`python -m experiments.serve RUN_DIR [flags]` (experiments/serve/cli.py)."""
from experiments.serve.cli import main

raise SystemExit(main())
