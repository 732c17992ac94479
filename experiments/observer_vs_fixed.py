"""Fixed depth vs depth observer with SMC-tanh: the paper's Fig. 9, 10 and 11.

Study ``observer`` of ``ibvs-jax reproduce`` (ibvs_jax/studies/observer.py), run alone. Writes
fig9_tracking_error_time.png, fig10_contour_error_time.png (errors against time),
fig11_observer_vs_fixed.png (averages with 95 % CIs) and depth_estimate.png (Ẑ against Z)
under DIR/figures/, and DIR/results.json and DIR/report.md for this study.

    python experiments/observer_vs_fixed.py --out results/observer_vs_fixed [--quick] [--devices N]
"""

import sys

from ibvs_jax import reproduce

if __name__ == "__main__":
    sys.exit(reproduce.main(sys.argv[1:], study="observer", name="observer_vs_fixed"))
