"""Gradient tuner vs CMA-ES on the same loss and the same rollout budget (issue 5, SPEC §6).

Thin wrapper of :mod:`ibvs_jax.studies.cmaes` (the comparison, its options and
outputs are documented there; the tuning study of ``ibvs-jax reproduce`` runs its
quick form at the full level). Writes ``tune_vs_cmaes.json``, ``.md`` and ``.png``
and ``gradient_loss.png`` to ``--out`` (default ``results/tune_vs_cmaes``).

    python experiments/tune_vs_cmaes.py --quick          # ~4 min on 2 shared cores
    python experiments/tune_vs_cmaes.py                  # full: ~25 min (+ lr 0.2 and 4-seed gradient runs)
    python experiments/tune_vs_cmaes.py --start poor --depth fixed --skip-cma   # target (b)
"""

import sys

from ibvs_jax.studies import cmaes

if __name__ == "__main__":
    sys.exit(cmaes.main(sys.argv[1:]))
