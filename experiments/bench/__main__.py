"""`python -m experiments.bench NAME [flags]`: the dispatcher in experiments/bench/__init__.py."""
from experiments.bench import main

main()
