"""The simulated camera view during contour following: the paper's Fig. 12.

Study ``camera_view`` of ``ibvs-jax reproduce`` (ibvs_jax/studies/camera_view.py), run alone. Writes
fig12_camera_view_montage.png (snapshots every 0.62 s of lap 2) and camera_view_lap2.gif
under DIR/figures/, and DIR/results.json and DIR/report.md for this study.

    python experiments/camera_view.py --out results/camera_view [--quick] [--devices N]
"""

import sys

from ibvs_jax import reproduce

if __name__ == "__main__":
    sys.exit(reproduce.main(sys.argv[1:], study="camera_view", name="camera_view"))
