"""Beyond the paper: curvature-scheduled gains and feed rate trained through the closed loop —
the lap time vs lap-2 max contour error front (hand gains, tuned constant gains, a tuned gain
schedule, a tuned gain + feed schedule), the minimum lap time under an error bound, and the
transfer of the learned schedules to two other contours (runs ~25 min at the full level).

Study ``schedules`` of ``ibvs-jax reproduce`` (ibvs_jax/studies/schedules.py), run alone. Writes
schedules_pareto.png, schedules_learned.png, schedules_along_path.png, schedules_transfer.png
under DIR/figures/, and DIR/results.json (its "schedules" entry holds "pareto") and DIR/report.md.

    python experiments/schedules.py --out results/schedules [--quick] [--devices N]
"""

import sys

from ibvs_jax import reproduce

if __name__ == "__main__":
    sys.exit(reproduce.main(sys.argv[1:], study="schedules", name="schedules"))
