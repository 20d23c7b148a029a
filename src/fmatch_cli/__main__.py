"""python -m fmatch_cli: the fmatch command (so that torchrun -m fmatch_cli train ... runs it)."""
from .cli import main

main()
