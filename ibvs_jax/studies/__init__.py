"""The studies of ``ibvs-jax reproduce``, one module each.

=================  ==========================================================
``pi_vs_smc``      Fig. 6/7/8: PI vs SMC-tanh, fixed depth, desired vs actual
                   contour with a zoom on the sharpest corner, mean and max
                   tracking / contour errors over many seeds with 95 % CIs,
                   and where on the contour the difference arises.
``observer``       Fig. 9/10/11: SMC-tanh with the fixed depth vs the depth
                   observer, errors against time, averages, Ẑ against Z.
``camera_view``    Fig. 12: the simulated camera view every 0.62 s (montage)
                   and an animated GIF of the second lap.
``tuning``         Gradient-tuned vs hand gains on held-out seeds, for PI and
                   SMC-tanh tuned by the same tuner on the same loss and seeds
                   (the fair version of the paper's headline); the CMA-ES
                   comparison (:mod:`.cmaes`) at the full level.
``rates``          Beyond the paper: dual-rate (50 Hz visual / 1 kHz joint)
                   vs single-rate loops (both at 50 Hz; both at 1 kHz).
``robustness``     Beyond the paper: image noise, measurement delay,
                   focal-length error and outliers, for PI, SMC and the tuned
                   gains.
``schedules``      Beyond the paper: curvature-scheduled gains and feed rate
                   trained through the loop — the lap time vs max contour error
                   front, minimum lap time at a bound, transfer to other contours.
=================  ==========================================================

A study module has ``NAME``, ``run(ctx) -> StudyResult`` (its numbers and
figures; ``ctx``: the :class:`~.base.Context` the studies of one run share, so
a baseline or the tuned gains are computed once), ``section(numbers, figures)``
(its part of report.md) and, where the paper makes claims, ``claims(numbers)``
(rows of the verdict table). :mod:`.report` writes ``results.json`` and
``report.md``; :mod:`ibvs_jax.reproduce` runs a selection of studies.
Shared parts: :mod:`.base` (levels, seeds, batches, context), :mod:`.stats`,
:mod:`.corners`, :mod:`.figures`, :mod:`.tables`.
"""

import argparse

from . import camera_view, observer, pi_vs_smc, rates, robustness, schedules, tuning

#: Study name → module, in the order ``reproduce`` runs them and the report shows them.
MODULES = {m.NAME: m for m in (pi_vs_smc, observer, camera_view, tuning, rates, robustness, schedules)}
STUDIES = tuple(MODULES)


class StudyNameError(argparse.ArgumentTypeError, ValueError):
    """An unknown study name: a ``ValueError``, and to argparse a type error that keeps its message."""


def parse_names(text: str) -> list:
    """``"tuning,rates"`` → ``["tuning", "rates"]`` (order kept, repeats dropped); also
    the argparse ``type`` of ``--only``, so names are checked before anything runs.

    Raises:
      StudyNameError: an empty or unknown name (the message lists the allowed ones).
    """
    names = [n.strip() for n in str(text).split(",")]
    bad = [n for n in names if n not in MODULES]
    if bad:
        what = "an empty study name" if bad[0] == "" else f"unknown study {bad[0]!r}"
        raise StudyNameError(f"{what} in {text!r}; allowed: {', '.join(STUDIES)}")
    return list(dict.fromkeys(names))
