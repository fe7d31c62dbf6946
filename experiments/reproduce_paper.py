"""Reproduce the chapter's section-5 simulation (Figs. 3-16) and its summary table.

Same as ``qcar-jax reproduce``:  python experiments/reproduce_paper.py [--out DIR]
"""

import sys

from qcar_jax.cli import main

if __name__ == "__main__":
    sys.exit(main(["reproduce", *sys.argv[1:]]))
