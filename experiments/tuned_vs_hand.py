"""Gradient-tuned vs hand gains on held-out seeds, and the fair PI vs SMC-tanh comparison
(both tuned by the same tuner on the same loss and seeds); the CMA-ES comparison of
experiments/tune_vs_cmaes.py at the full level.

Study ``tuning`` of ``ibvs-jax reproduce`` (ibvs_jax/studies/tuning.py), run alone. Writes
tuning_loss.png, tuned_vs_hand.png, contour_error_along_path_tuned.png (and cmaes/)
under DIR/figures/, and DIR/results.json and DIR/report.md for this study.

    python experiments/tuned_vs_hand.py --out results/tuned_vs_hand [--quick] [--devices N]
"""

import sys

from ibvs_jax import reproduce

if __name__ == "__main__":
    sys.exit(reproduce.main(sys.argv[1:], study="tuning", name="tuned_vs_hand"))
