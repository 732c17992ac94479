"""`ibvs-jax reproduce` (ibvs_jax/reproduce.py, ibvs_jax/studies/, ibvs_jax/camera_view.py).

* the statistics and verdict rules against independent references (scipy,
  hand-built cases);
* the "near a corner" mask on a shape with known corners;
* the camera view's projection of the arm against robot + camera;
* the CI smoke test: ``ibvs-jax reproduce --quick`` in a subprocess
  (float32, 2 host devices, through the CLI's ``main``), checking that the
  report, results.json (with the claim verdicts) and every figure are written;
  the same run's results.json against a golden file (below);
* ``--only``: names checked before anything runs, only those studies run.

Golden file. ``tests/data/reproduce_quick_golden.json`` is the results.json of
that run (float32, 2 host devices) made by the code before the studies were
split into modules (commit 4b0a376, from cae465f), with the keys of
:data:`GOLDEN_EXCLUDE` (timings, versions, file sizes) dropped. Every other key
and value must match: strings, ints and bools exactly, floats to
rtol 1e-6 / atol 1e-9 — except under the prefixes of :data:`GOLDEN_LOOSE`
(gradient-tuned runs amplify round-off, and a CPU with other vector units
compiles other round-off). With encoder quantisation on, any change of the
compiled program (a fusion, an FMA) moves the numbers at the round-off level
and the tuned ones by more. A change that is *meant* to move the numbers (the
simulator, a study) regenerates it: ``IBVS_JAX_WRITE_GOLDEN=1 pytest
tests/test_reproduce.py -k golden`` (then review the diff of the JSON).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy import stats

from ibvs_jax import reproduce as R

PNG = b"\x89PNG\r\n\x1a\n"
GIF = b"GIF89a"
GOLDEN = Path(__file__).parent / "data" / "reproduce_quick_golden.json"
#: Keys (at any depth) not compared with the golden file: wall times, versions and the
#: GIF's size in bytes (its encoder's version), none of them a result.
GOLDEN_EXCLUDE = frozenset({"runtime_s", "timings", "versions", "wall_s", "val_wall_s", "gif_bytes"})


# --------------------------------------------------------------------------- statistics


def test_ci95_matches_scipy_t_interval():
    x = np.random.default_rng(1).normal(0.4, 0.05, 37)
    st = R.ci95(np.concatenate([x, [np.nan]]))
    lo, hi = stats.t.interval(0.95, len(x) - 1, loc=x.mean(), scale=stats.sem(x))
    assert st["n"] == 37 and st["n_nonfinite"] == 1
    assert st["mean"] == pytest.approx(x.mean(), rel=1e-12)
    assert st["ci95"] == pytest.approx((hi - lo) / 2, rel=1e-10)


def test_paired_matches_ttest_rel_and_counts():
    rng = np.random.default_rng(2)
    b = rng.normal(1.0, 0.2, 50)
    a = b - 0.05 + rng.normal(0, 0.01, 50)
    d = R.paired(a, b)
    assert d["diff"] == pytest.approx(np.mean(a - b), rel=1e-12)
    assert d["p"] == pytest.approx(stats.ttest_rel(a, b).pvalue, rel=1e-9)
    lo, hi = stats.t.interval(0.95, 49, loc=np.mean(a - b), scale=stats.sem(a - b))
    assert d["ci95"] == pytest.approx((hi - lo) / 2, rel=1e-10)
    assert d["rel_pct"] == pytest.approx(100 * np.mean(a - b) / np.mean(b), rel=1e-12)
    assert d["frac_a_lower"] == np.mean(a < b)
    assert R.verdict(d) == "better"
    assert R.verdict(R.paired(b, a)) == "worse"


def test_gains_jsonable_keeps_seven_significant_digits_of_small_gains():
    from ibvs_jax.studies.base import gains_jsonable

    g = {"smc.Kb": np.array([3.7e-7, 0.374612345]), "smc.k": np.float32(6.0023541), "pi.Ki": np.array(123456.789)}
    out = json.loads(json.dumps(gains_jsonable(g)))
    assert out["smc.Kb"][0] > 0.0  # 6 decimals wrote 0, which the scenario checks refuse when read back
    for k, v in g.items():
        np.testing.assert_allclose(out[k], np.asarray(v, np.float64), rtol=5e-7)


def test_verdict_rules():
    v = R.verdict
    assert v({"diff": -0.1, "ci95": 0.05}) == "better"
    assert v({"diff": -0.1, "ci95": 0.2}) == "tie"
    assert v({"diff": 0.1, "ci95": 0.05}) == "worse"
    assert v({"diff": None}) == "n/a"
    cv = R.claim_verdict
    assert cv({"a": "better", "b": "better"}) == "holds"
    assert cv({"a": "better", "b": "tie"}) == "partly"
    assert cv({"a": "better", "b": "worse"}) == "mixed"
    assert cv({"a": "tie", "b": "worse"}) == "does not hold"


def _verdict_from_numbers(d: dict) -> str:
    """The report's rule, restated independently of ``R.verdict``: a paired a − b is
    'better' when its whole 95 % CI is below 0, 'worse' when above, else 'tie'."""
    if d.get("diff") is None:
        return "n/a"
    ci = math.nan if d.get("ci95") is None else float(d["ci95"])
    if d["diff"] + ci < 0:
        return "better"
    if d["diff"] - ci > 0:
        return "worse"
    return "tie"


def _claim_from_verdicts(vs) -> str:
    """Restated independently of ``R.claim_verdict``: holds = better everywhere; partly =
    better somewhere, never worse; mixed = better somewhere, worse elsewhere."""
    vs = list(vs)
    if vs and all(v == "better" for v in vs):
        return "holds"
    if "better" in vs:
        return "mixed" if "worse" in vs else "partly"
    return "does not hold"


def _check_claim_verdicts(claims: list) -> None:
    """Each claim's per-category verdicts and overall verdict are the ones its own
    numbers imply (recomputed here from the paired differences it carries)."""
    assert claims
    for c in claims:
        if c["id"] == "smc_better_at_corners":
            # one verdict per corner and per corner peak, in that order; without corners the pooled one
            per = [_verdict_from_numbers(pc[k]) for pc in c["per_corner"] for k in ("a_minus_b", "peak_a_minus_b")]
            assert list(c["per_category"].values()) == per, c
            pooled = _verdict_from_numbers(c["numbers"]["contour_corner"])
            expected = _claim_from_verdicts(per) if per else {"better": "holds", "n/a": "n/a"}.get(pooled,
                                                                                                  "does not hold")
        else:
            assert set(c["numbers"]) == set(R.CATEGORIES), c["id"]
            per = {k: _verdict_from_numbers(c["numbers"][k]) for k in R.CATEGORIES}
            assert c["per_category"] == per, (c["id"], c["per_category"], per)
            expected = _claim_from_verdicts(per.values())
        assert c["verdict"] == expected, (c["id"], c["verdict"], expected)
    by_id = {c["id"]: c for c in claims}
    if "observer_beats_fixed" in by_id and "observer_beats_fixed_noise_free" in by_id:
        assert (by_id["observer_beats_fixed"]["noise_free_per_category"]
                == by_id["observer_beats_fixed_noise_free"]["per_category"])


def test_claims_from_constructed_results():
    better = {"diff": -0.05, "ci95": 0.01, "rel_pct": -10.0, "rel_ci95_pct": 2.0, "p": 1e-6, "frac_a_lower": 0.9}
    worse = {"diff": 0.05, "ci95": 0.01, "rel_pct": 5.0, "rel_ci95_pct": 1.0, "p": 1e-6, "frac_a_lower": 0.1}
    cats = R.CATEGORIES
    studies = {
        "pi_vs_smc": {"verdicts": {k: "better" for k in cats}, "smc_minus_pi": {k: better for k in cats},
                      "corners": {"smc_minus_pi": {"contour_corner": better, "contour_straight": worse}}},
        "observer": {"verdicts": {k: ("worse" if k == "tracking_mean" else "better") for k in cats},
                     "observer_minus_fixed": {k: (worse if k == "tracking_mean" else better) for k in cats},
                     "noise_free": {"observer_minus_fixed": {k: better for k in cats}}},
    }
    c = {x["id"]: x for x in R.claims(studies)}
    assert c["smc_beats_pi"]["verdict"] == "holds"
    assert c["smc_better_at_corners"]["verdict"] == "holds"
    assert c["smc_better_at_corners"]["advantage_larger_at_corners"] is True  # −10 % there vs +5 % elsewhere
    assert c["observer_beats_fixed_noise_free"]["verdict"] == "holds"
    assert c["observer_beats_fixed"]["verdict"] == "mixed"
    # tracking: mean of (+5 %, −10 %) → 2.5 % better; contour: 10 % better → not "mainly tracking"
    assert c["observer_beats_fixed"]["mean_improvement_pct"]["tracking"] == pytest.approx(2.5)
    assert c["observer_beats_fixed"]["mainly_tracking"] is False
    assert "smc_beats_pi_fair" not in c  # no tuning study, no fair verdict
    _check_claim_verdicts(list(c.values()))
    # per corner: corner 1 better, its error peak a tie -> "partly"; corner 2 worse too -> "mixed"
    tie = dict(better, diff=-0.005)
    pc = [{"corner": 1, "radius_px": 23.0, "a_minus_b": better, "peak_a_minus_b": tie}]
    studies["pi_vs_smc"]["corners"]["per_corner_smc_minus_pi"] = pc
    c = {x["id"]: x for x in R.claims(studies)}
    assert c["smc_better_at_corners"]["verdict"] == "partly"
    _check_claim_verdicts(list(c.values()))
    pc.append({"corner": 2, "radius_px": 11.0, "a_minus_b": worse, "peak_a_minus_b": better})
    c = {x["id"]: x for x in R.claims(studies)}
    assert c["smc_better_at_corners"]["verdict"] == "mixed"
    _check_claim_verdicts(list(c.values()))


# --------------------------------------------------------------------------- corner mask


def _rounded_rectangle(w, h, r, spacing=1.2):
    """Closed outline (counter-clockwise in (u, v)) of a w×h rectangle with corner radius r, px."""
    pieces = []
    cx = [w / 2 - r, -(w / 2 - r), -(w / 2 - r), w / 2 - r]
    cy = [h / 2 - r, h / 2 - r, -(h / 2 - r), -(h / 2 - r)]
    for k in range(4):
        a0 = k * math.pi / 2
        n = max(2, int(math.pi / 2 * r / spacing))
        th = a0 + np.linspace(0, math.pi / 2, n, endpoint=False)
        pieces.append(np.stack([cx[k] + r * np.cos(th), cy[k] + r * np.sin(th)], axis=-1))
        # straight edge to the next corner
        p0 = np.array([cx[k] + r * math.cos(a0 + math.pi / 2), cy[k] + r * math.sin(a0 + math.pi / 2)])
        k1 = (k + 1) % 4
        p1 = np.array([cx[k1] + r * math.cos(a0 + math.pi / 2), cy[k1] + r * math.sin(a0 + math.pi / 2)])
        m = max(2, int(np.linalg.norm(p1 - p0) / spacing))
        t = np.linspace(0, 1, m, endpoint=False)[:, None]
        pieces.append(p0 + t * (p1 - p0))
    return np.concatenate(pieces) + np.array([320.0, 256.0])


def test_corner_mask_on_rounded_rectangle():
    from ibvs_jax import ph_spline

    w, h, r = 300.0, 160.0, 15.0  # radius 15 px < CORNER_RADIUS_PX: four sharp corners
    spl = ph_spline.fit_closed(_rounded_rectangle(w, h, r))
    info = R.PathInfo(spl)
    length = 2 * (w - 2 * r) + 2 * (h - 2 * r) + 2 * math.pi * r
    assert info.length == pytest.approx(length, rel=2e-3)
    # C2 interpolation overshoots the curvature where an arc meets a line (κ jumps there): ≈ 12 % here.
    assert 0.8 * r < info.sharpest_radius < 1.02 * r
    # Each corner arc (π r / 2) is widened by CORNER_AFTER_PX behind and CORNER_BEFORE_PX ahead.
    # The spline's curvature passes 1/40 px⁻¹ a little outside the arc (C2 transition), so allow a few px.
    expected = 4 * (math.pi * r / 2 + R.CORNER_AFTER_PX + R.CORNER_BEFORE_PX) / length
    frac = info.near.mean()
    assert abs(frac - expected) < 4 * 4.0 / length, (frac, expected)
    # Four separate corner regions, each with the corner's radius (within the C2 overshoot).
    assert info.n_regions == 4
    np.testing.assert_allclose(info.region_radius, r, rtol=0.2)
    assert sorted(np.bincount(info.region)[1:] > 0) == [True] * 4
    # The middle of a long edge is not near a corner; the middle of a corner arc is.
    mid_edge = np.argmin(np.abs(info.point[:, 1] - (256.0 + h / 2)) + np.abs(info.point[:, 0] - 320.0))
    assert not info.near[mid_edge]
    c = np.array([320.0 + w / 2 - r, 256.0 + h / 2 - r]) + r * np.array([math.cos(math.pi / 4), math.sin(math.pi / 4)])
    assert info.near[np.argmin(np.linalg.norm(info.point - c, axis=1))]


# --------------------------------------------------------------------------- camera view


def test_camera_view_projects_the_arm_like_robot_and_camera():
    import ibvs_jax as ij
    from ibvs_jax import camera, camera_view, robot

    sc = ij.default_scenario()
    q = np.array([[0.2, 1.1], [-0.3, 1.6], [0.05, 0.9]])
    t = np.arange(3) * 0.02
    tip_px = np.asarray(camera.project(sc.camera, robot.forward_kinematics(sc.robot, q)))
    img = np.full((sc.camera.height, sc.camera.width), 200, np.uint8)
    view = camera_view.ViewData(sc, t, q, tip_px, image=img, desired=tip_px)
    np.testing.assert_allclose(view.tip_px, tip_px, atol=1e-6)
    l1 = float(sc.robot.l[0])
    elbow = np.stack([l1 * np.cos(q[:, 0]), l1 * np.sin(q[:, 0])], -1)
    np.testing.assert_allclose(view.elbow_px, np.asarray(camera.project(sc.camera, elbow)), atol=1e-6)
    k = int(np.argmax(np.all((tip_px > 10) & (tip_px < [sc.camera.width - 10, sc.camera.height - 10]), axis=1)))
    fr = camera_view.render_frame(view, k, label="")
    assert fr.shape == (sc.camera.height, sc.camera.width, 3) and fr.dtype == np.uint8
    u, v = np.round(tip_px[k]).astype(int)
    assert tuple(fr[v, u]) == camera_view.TIP_RGB  # the tip dot is drawn where the arm's tip projects
    idx = camera_view.frame_indices(np.arange(100) * 0.02, 0.3, 1.6, 0.62)
    np.testing.assert_array_equal(idx, [15, 46, 77])


# --------------------------------------------------------------------------- CLI and smoke run


def test_cli_reproduce_options():
    from ibvs_jax.cli import build_parser

    args = build_parser().parse_args(["reproduce", "--quick", "--out", "x"])
    assert args.quick and args.out == "x"
    assert set(R.LEVELS) == {"full", "quick", "smoke"}
    for lv in R.LEVELS.values():
        assert lv.n_main % lv.chunk == 0 and lv.n_sweep % lv.chunk == 0  # one batch shape per level
    assert R.LEVELS["full"].n_main >= 100  # the issue: ≥ 100 seeds for the Fig. 8 analogue
    with pytest.raises(ValueError, match="unknown study"):
        R.run("unused", studies=["nope"], progress=False)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """`ibvs-jax reproduce --quick` as a user runs it (the CLI's main, 2 host devices, a
    cold compile cache), once for the tests below."""
    tmp = tmp_path_factory.mktemp("reproduce")
    out = tmp / "rep"
    env = dict(os.environ, IBVS_JAX_CACHE_DIR=str(tmp / "xla"), MPLBACKEND="Agg")
    env.pop("XLA_FLAGS", None)
    cli = "import sys; from ibvs_jax.cli import main; sys.exit(main())"
    proc = subprocess.run([sys.executable, "-c", cli, "reproduce", "--quick", "--out", str(out), "--devices", "2",
                           "--json"], capture_output=True, text=True, env=env, timeout=900)
    return SimpleNamespace(proc=proc, out=out)


@pytest.mark.slow
def test_quick_run_writes_report_results_and_figures(quick_run):
    # The CI smoke test of the issue: every artefact of the quick run.
    proc, out = quick_run.proc, quick_run.out
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    doc = json.loads((out / "results.json").read_text())
    assert doc["meta"]["level"] == "quick" and doc["meta"]["studies"] == list(R.STUDIES)
    assert summary["claims"] == doc["claims"]
    ids = {c["id"]: c for c in doc["claims"]}
    assert {"smc_beats_pi", "smc_better_at_corners", "smc_beats_pi_fair",
            "observer_beats_fixed", "observer_beats_fixed_equal_gain", "observer_beats_fixed_noise_free"} <= set(ids)
    _check_claim_verdicts(doc["claims"])  # every verdict is the one its numbers imply
    expected = {"fig6", "fig7", "fig8", "along_path", "fig9", "fig10", "fig11", "depth", "fig12", "gif", "rates",
                "rates_grid", "robustness", "tuning_loss", "tuned_vs_hand", "along_path_tuned"}
    assert expected <= set(doc["figures"])
    report = (out / "report.md").read_text()
    for key, f in doc["figures"].items():
        p = out / f["path"]
        data = p.read_bytes()
        assert len(data) > 1000, key
        assert data.startswith(GIF if p.suffix == ".gif" else PNG), key
        assert f["path"] in report, key
    assert "## Verdicts on the paper's claims" in report
    # numbers in the report come from results.json
    st = doc["studies"]["pi_vs_smc"]
    assert f"{st['smc']['contour_mean']['mean']:.3f}" in report
    assert st["smc"]["n_seeds"] == R.LEVELS["quick"].n_main
    # the tuner ran and improved both controllers on held-out seeds; CMA-ES is full-level only
    tun = doc["studies"]["tuning"]
    assert tun["cmaes"]["status"] == "skipped"
    for ctrl in ("smc_tanh", "pi"):
        d = tun[ctrl]["tuned_minus_hand"]["contour_rms"]
        assert d["diff"] + d["ci95"] < 0, (ctrl, d)
    # the multi-start tuner: start 0 is the hand gains; every start is in exactly one basin, and
    # basin 0 holds the best start; the PI that linearises the tuned SMC (K_p = k + K_s K_b, K_i = k K_s K_b)
    P = R.LEVELS["quick"].tune_starts
    for ctrl in ("smc_tanh", "pi"):
        bs = tun[ctrl]["basins"]
        assert [st["start"] for st in bs["starts"]] == list(range(P))
        for name, g in bs["starts"][0]["gains_start"].items():
            np.testing.assert_allclose(g, tun[ctrl]["gains_hand"][name], rtol=1e-6)
        assert sorted(i for b in bs["basins"] for i in b["starts"]) == list(range(P))
        assert bs["basins"][0]["best_val"] == min(st["best_val"] for st in bs["starts"])
        assert all(bs["starts"][i]["basin"] == b["basin"] for b in bs["basins"] for i in b["starts"])
    g = tun["smc_tanh"]["gains_tuned"]
    k, Ks, Kb = (np.asarray(g[n]) for n in ("smc.k", "smc.Ks", "smc.Kb"))
    pl = tun["fair"]["pi_linearised"]
    np.testing.assert_allclose(pl["gains"]["pi.Kp"], k + Ks * Kb, rtol=1e-4)
    np.testing.assert_allclose(pl["gains"]["pi.Ki"], k * Ks * Kb, rtol=1e-4)
    # tune(robust=True) runs at the full level only (CI time); its sweep is checked there
    assert doc["studies"]["robustness"]["robust_vs_hand"] == {}
    assert "Which basin each start ended in" in report
    assert doc["meta"]["runtime_s"] > 0 and doc["meta"]["versions"]["jax"]
    # the schedules study (issue 15) at its quick level: the hand gains, an untrained feed
    # schedule and the calibrating filter on the hand gains, on the same held-out seeds; its JSON
    # also in DIR/schedules.json
    sch = doc["studies"]["schedules"]
    assert [p["variant"] for p in sch["pareto"]] == ["hand", "gain + feed schedule", "calibrating filter"]
    # untrained, the filter already halves the hand gains' lap-2 max error (measured 1.29 -> 0.53 px)
    pts = {p["variant"]: p for p in sch["pareto"]}
    assert pts["calibrating filter"]["contour_max_px"] < 0.6 * pts["hand"]["contour_max_px"]
    for p in sch["pareto"]:
        assert p["n_seeds"] == R.LEVELS["quick"].sched_eval and p["n_nonfinite"] == 0
        assert 17.3 < p["lap_time_s"] < 17.7 and p["contour_max_px"] >= p["contour_rms_px"] > 0  # the same lap time
    assert json.loads((out / "schedules.json").read_text())["pareto"] == sch["pareto"]
    assert {"pareto", "learned", "along"} <= set(doc["figures"])


def _golden_view(x):
    """``x`` without the :data:`GOLDEN_EXCLUDE` keys."""
    if isinstance(x, dict):
        return {k: _golden_view(v) for k, v in x.items() if k not in GOLDEN_EXCLUDE}
    if isinstance(x, list):
        return [_golden_view(v) for v in x]
    return x


#: Path prefixes compared loosely, (rtol, atol): a gradient-tuned run feeds round-off back into
#: the dynamics, where encoder quantisation amplifies it. Measured: the same code compiled for
#: AVX2 instead of AVX-512 (``XLA_FLAGS=--xla_cpu_max_isa=AVX2``) moved 62 values under
#: ``.studies.tuning.multistart`` by up to 5.7 % and nothing else beyond 1e-6.
GOLDEN_LOOSE = {".studies.tuning": (0.15, 1e-6), ".studies.schedules": (0.15, 1e-6)}


def _differences(got, want, path="", out=None, rtol=1e-6, atol=1e-9, loose=None) -> list:
    """Every place where ``got`` differs from ``want``: keys, lengths and types;
    strings, ints, bools and None exactly; floats to ``atol + rtol |want|`` (NaN = NaN),
    or to the tolerances of the first ``loose`` prefix of their path."""
    out = [] if out is None else out
    loose = {} if loose is None else loose
    for prefix, tol in loose.items():
        if path == prefix or path.startswith(prefix + ".") or path.startswith(prefix + "["):
            rtol, atol, loose = tol[0], tol[1], {}
            break
    if isinstance(want, dict) and isinstance(got, dict):
        for k in sorted(set(want) | set(got), key=str):
            if k not in got:
                out.append(f"{path}.{k}: missing")
            elif k not in want:
                out.append(f"{path}.{k}: not in the golden file")
            else:
                _differences(got[k], want[k], f"{path}.{k}", out, rtol, atol, loose)
    elif isinstance(want, list) and isinstance(got, list):
        if len(got) != len(want):
            out.append(f"{path}: length {len(got)}, golden {len(want)}")
        for i, (g, w) in enumerate(zip(got, want)):
            _differences(g, w, f"{path}[{i}]", out, rtol, atol, loose)
    elif isinstance(want, float) and isinstance(got, float):
        if not (got == want or (math.isnan(got) and math.isnan(want)) or abs(got - want) <= atol + rtol * abs(want)):
            out.append(f"{path}: {got!r}, golden {want!r}")
    elif type(got) is not type(want) or got != want:
        out.append(f"{path}: {got!r}, golden {want!r}")
    return out


def test_golden_comparison_finds_differences():
    # the comparison can fail: a float beyond the tolerance, an int, a string, a key, a length, a type
    want = {"a": 1.0, "b": [1, 2], "c": "x", "d": {"e": None}, "f": float("nan"), "timings": {"t": 1.0}}
    assert _differences(_golden_view(want), _golden_view(dict(want, timings={"t": 9.0}))) == []
    assert _differences({**want, "a": 1.0 + 1e-7}, want) == []
    assert _differences({**want, "a": 1.0 + 1e-5}, want) == [".a: 1.00001, golden 1.0"]
    assert _differences({**want, "b": [1, 3]}, want) == [".b[1]: 3, golden 2"]
    assert _differences({**want, "b": [1]}, want) == [".b: length 1, golden 2"]
    assert _differences({**want, "c": "y"}, want) == [".c: 'y', golden 'x'"]
    assert _differences({**want, "b": [1, 2.0]}, want) == [".b[1]: 2.0, golden 2"]
    assert _differences({**want, "d": {}}, want) == [".d.e: missing"]
    assert _differences({**want, "g": 0}, want) == [".g: not in the golden file"]
    # loose prefixes: a tuned value may move by round-off amplified, not by 20 %, and not a string
    tuned = {"studies": {"tuning": {"x": 1.0, "v": "holds"}, "rates": {"x": 1.0}}}
    moved = {"studies": {"tuning": {"x": 1.05, "v": "holds"}, "rates": {"x": 1.0}}}
    assert _differences(moved, tuned, loose=GOLDEN_LOOSE) == []
    assert _differences(moved, tuned) == [".studies.tuning.x: 1.05, golden 1.0"]
    far = {"studies": {"tuning": {"x": 1.2, "v": "mixed"}, "rates": {"x": 1.05}}}
    assert _differences(far, tuned, loose=GOLDEN_LOOSE) == [
        ".studies.rates.x: 1.05, golden 1.0", ".studies.tuning.v: 'mixed', golden 'holds'",
        ".studies.tuning.x: 1.2, golden 1.0"]


@pytest.mark.slow
def test_quick_run_matches_the_golden_results(quick_run):
    # No behaviour change: results.json of the quick run (same seeds, levels and compiled
    # programs) equals the one made before the studies were split into modules.
    assert quick_run.proc.returncode == 0, quick_run.proc.stderr[-3000:]
    got = _golden_view(json.loads((quick_run.out / "results.json").read_text()))
    if os.environ.get("IBVS_JAX_WRITE_GOLDEN"):
        GOLDEN.write_text(json.dumps(got, indent=1, ensure_ascii=False) + "\n")
        pytest.skip(f"wrote {GOLDEN}")
    diff = _differences(got, json.loads(GOLDEN.read_text()), loose=GOLDEN_LOOSE)
    assert not diff, f"{len(diff)} differences from {GOLDEN.name}, e.g.:\n" + "\n".join(diff[:30])


# --------------------------------------------------------------------------- --only


def test_only_checks_names_before_anything_runs(capsys):
    from ibvs_jax import cli

    args = cli.build_parser().parse_args(["reproduce", "--only", "tuning, rates,tuning"])
    assert args.studies == ["tuning", "rates"]
    assert cli.build_parser().parse_args(["reproduce"]).studies is None
    for bad, what in (("tuning,nope", "unknown study 'nope'"), ("tuning,", "an empty study name")):
        with pytest.raises(SystemExit) as ei:
            cli.main(["reproduce", "--only", bad, "--out", "unused"])
        assert ei.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and what in err[0] and "allowed: " + ", ".join(R.STUDIES) in err[0], err
        assert "Traceback" not in err[0]
    with pytest.raises(SystemExit):
        R.main(["--only", "nope"])
    assert "unknown study 'nope'" in capsys.readouterr().err


def test_only_runs_the_selected_studies(tmp_path, monkeypatch):
    from ibvs_jax import cli

    ran = []

    def fake(name):
        def run(ctx):
            ran.append(name)
            return R.StudyResult({"value": len(ran)}, {f"{name}_fig": ctx.figure(str(ctx.out / "x.png"), name)})

        return run

    monkeypatch.setattr(R, "_STUDY_FNS", {n: fake(n) for n in R.STUDIES})
    for n in R.STUDIES:  # the real sections need the real numbers
        monkeypatch.setattr(R.MODULES[n], "section", lambda numbers, figs, n=n: [f"## section {n}\n"])
    args = cli.build_parser().parse_args(["reproduce", "--only", "rates,tuning", "--out", str(tmp_path), "--json"])
    args.level = "smoke"
    assert R.cli(args) == 0
    doc = json.loads((tmp_path / "results.json").read_text())
    assert ran == ["rates", "tuning"] and doc["meta"]["studies"] == ["rates", "tuning"]
    assert doc["studies"] == {"rates": {"value": 1}, "tuning": {"value": 2}}
    assert doc["figures"] == {"rates_fig": {"path": "x.png", "caption": "rates"},
                              "tuning_fig": {"path": "x.png", "caption": "tuning"}}
    assert doc["claims"] == []  # the claims come from the numbers, and these have none
    report = (tmp_path / "report.md").read_text()
    assert "## section rates" in report and "## section tuning" in report and "## section observer" not in report
