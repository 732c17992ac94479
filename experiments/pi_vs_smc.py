"""PI vs SMC-tanh with a fixed depth: the paper's Fig. 6, 7 and 8.

Study ``pi_vs_smc`` of ``ibvs-jax reproduce`` (ibvs_jax/studies/pi_vs_smc.py), run alone. Writes
fig6_pi_contour.png, fig7_smc_contour.png (desired vs actual contour, zoom on the sharpest corner),
fig8_pi_vs_smc.png (mean and max tracking / contour errors with 95 % CIs) and
contour_error_along_path.png (where on the contour the two differ)
under DIR/figures/, and DIR/results.json and DIR/report.md for this study.

    python experiments/pi_vs_smc.py --out results/pi_vs_smc [--quick] [--devices N]
"""

import sys

from ibvs_jax import reproduce

if __name__ == "__main__":
    sys.exit(reproduce.main(sys.argv[1:], study="pi_vs_smc", name="pi_vs_smc"))
