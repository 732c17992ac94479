"""Benchmark of the feed-rate interpolator (ibvs_jax.interpolator, issue 2).

On the default contour (``sim.default_path()``: the PH spline fitted to the
built-in image) with the default feed-rate profile
(``sim.profile(default_scenario())``, 2 laps, S-curve) at Tv = 0.02 s, prints
for each method of :data:`ibvs_jax.interpolator.METHODS`:

* the feed-rate fluctuation ``|Δ/T − V_ref|/V_ref`` of
  :func:`~ibvs_jax.interpolator.feedrate_fluctuation` (``reference="mean"``),
  mean and max, with both measures of ``Δ`` (``"arc"``: arc length along the
  spline, the integrator's own error; ``"chord"``: ``‖f*ᵢ₊₁ − f*ᵢ‖``, the
  classic CNC measure), over the whole move and over the constant-feed middle
  part only (the cruise phase; acceleration/deceleration phases excluded);
* the time per interpolated step of the jitted ``interpolate`` scan (compile
  timed separately; minimum over repeats).

It prints a markdown table and writes the numbers to a JSON file.

Usage::

    python benchmarks/bench_interpolator.py [--float32] [--repeats 20] [--out results/bench_interpolator.json]
"""

from __future__ import annotations

import argparse
import json
import os
import timeit
from pathlib import Path

import jax
import numpy as np

DEFAULT_OUT = Path(__file__).resolve().parent.parent / "results" / "bench_interpolator.json"


def _cruise_window(profile) -> tuple[float, float]:
    """(start, end) s of the constant-feed phase: the middle phase of the
    symmetric profile (phase 4 of the S-curve's 7, phase 2 of the trapezoid's 3)."""
    sw = np.asarray(profile.switch_times)
    k = len(np.asarray(profile.phase_durations)) // 2
    return float(sw[k]), float(sw[k + 1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--float32", action="store_true", help="run in float32 (default: float64)")
    ap.add_argument("--repeats", type=int, default=20, help="timing repeats (minimum is reported)")
    ap.add_argument("--Tv", type=float, default=0.02, help="interpolation period, s")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help="JSON output file")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", not args.float32)  # before any array exists

    import ibvs_jax as ij
    from ibvs_jax import interpolator, sim

    sc = ij.default_scenario()
    spline = sim.default_path()
    prof = sim.profile(sc)
    Tv = args.Tv
    n_steps = int(np.ceil(float(prof.duration) / Tv)) + 2  # the whole move, ending at rest
    c0, c1 = _cruise_window(prof)
    t = np.arange(n_steps - 1) * Tv
    cruise = (t >= c0) & (t + Tv <= c1)  # steps entirely inside the constant-feed phase

    dev = jax.devices()[0]
    dtype = "float32" if args.float32 else "float64"
    print(
        f"device: {dev.platform} ({dev.device_kind}); dtype: {dtype}; jax {jax.__version__}; "
        f"path: {spline.n_segments} segments, {float(spline.length):.2f} px/lap; profile: {prof.kind}, "
        f"{float(prof.length):.1f} px, V = {float(prof.v):g} px/s, {float(prof.duration):.3f} s; "
        f"Tv = {Tv} s; {n_steps} steps, cruise {c0:.3f}–{c1:.3f} s ({int(cruise.sum())} steps)"
    )

    rows = []
    for method in interpolator.METHODS:
        run = jax.jit(lambda sp, pr, m=method: interpolator.interpolate(sp, pr, Tv, n_steps, m))
        t0 = timeit.default_timer()
        compiled = run.lower(spline, prof).compile()
        compile_s = timeit.default_timer() - t0
        path = jax.block_until_ready(compiled(spline, prof))
        reps = timeit.repeat(lambda: jax.block_until_ready(compiled(spline, prof)), number=1, repeat=args.repeats)
        row = dict(method=method, compile_s=compile_s, run_s=min(reps), us_per_step=min(reps) / n_steps * 1e6)
        for measure in interpolator.MEASURES:
            fl = interpolator.feedrate_fluctuation(spline, prof, path, measure=measure)
            per = np.asarray(fl.per_step)
            mask = np.asarray(fl.valid) & cruise
            row[f"{measure}_mean"] = float(fl.mean)
            row[f"{measure}_max"] = float(fl.max)
            row[f"{measure}_cruise_mean"] = float(per[mask].mean())
            row[f"{measure}_cruise_max"] = float(per[mask].max())
        rows.append(row)

    head = ("| method | arc mean | arc max | chord mean | chord max | cruise arc mean | cruise arc max "
            "| cruise chord mean | cruise chord max | µs/step | compile s |")
    print()
    print(head)
    print("|" + "---|" * head.count(" | ") + "---|")
    for r in rows:
        print(
            f"| {r['method']} | {r['arc_mean']:.2e} | {r['arc_max']:.2e} | {r['chord_mean']:.2e} "
            f"| {r['chord_max']:.2e} | {r['arc_cruise_mean']:.2e} | {r['arc_cruise_max']:.2e} "
            f"| {r['chord_cruise_mean']:.2e} | {r['chord_cruise_max']:.2e} | {r['us_per_step']:.2f} "
            f"| {r['compile_s']:.2f} |"
        )
    print(
        "\nFluctuation = |Δ/T − V_ref|/V_ref with V_ref the profile's mean feed over the step "
        "(interpolator.feedrate_fluctuation, reference='mean'); rest periods skipped. "
        "'cruise' = steps inside the constant-feed phase only."
    )

    out = dict(
        machine=dict(platform=dev.platform, device_kind=dev.device_kind, jax=jax.__version__,
                     cpu_count=os.cpu_count(), loadavg=os.getloadavg()),
        config=dict(dtype=dtype, Tv=Tv, n_steps=n_steps, repeats=args.repeats, profile=prof.kind,
                    length_px=float(prof.length), feed_px_s=float(prof.v), duration_s=float(prof.duration),
                    cruise_s=[c0, c1], cruise_steps=int(cruise.sum()), lap_length_px=float(spline.length),
                    segments=int(spline.n_segments)),
        results=rows,
    )
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(out, fh, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
