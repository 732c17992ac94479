"""Beyond the paper: dual-rate (50 Hz visual / 1 kHz joint) vs single-rate loops
(both at 50 Hz, with re-tuned joint and visual gains; both at 1 kHz, a 1 kHz camera).

Study ``rates`` of ``ibvs-jax reproduce`` (ibvs_jax/studies/rates.py), run alone. Writes
rates_dual_vs_single.png and rates_single50_grid.png
under DIR/figures/, and DIR/results.json and DIR/report.md for this study.

    python experiments/dual_vs_single_rate.py --out results/dual_vs_single_rate [--quick] [--devices N]
"""

import sys

from ibvs_jax import reproduce

if __name__ == "__main__":
    sys.exit(reproduce.main(sys.argv[1:], study="rates", name="dual_vs_single_rate"))
