"""Beyond the paper: robustness to image noise (0-2 px), measurement delay (0-3 frames),
focal-length error (±10 %) and outliers, for PI, SMC-tanh and their tuned gains
(runs the tuning study first for the tuned gains).

Study ``robustness`` of ``ibvs-jax reproduce`` (ibvs_jax/studies/robustness.py), run alone. Writes
robustness.png
under DIR/figures/, and DIR/results.json and DIR/report.md for this study.

    python experiments/robustness.py --out results/robustness [--quick] [--devices N]
"""

import sys

from ibvs_jax import reproduce

if __name__ == "__main__":
    sys.exit(reproduce.main(sys.argv[1:], study="robustness", name="robustness"))
