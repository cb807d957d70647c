"""The paper-reproduction job (`koopreach.paper`) and the ``koopreach`` command."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import same_color
from matplotlib.figure import Figure
from matplotlib.path import Path as PolygonPath

from koopreach import Ball, quarter_car, sensitivity
from koopreach.cli import main
from koopreach.paper import (
    CENTER,
    FIGURES,
    RADIUS,
    RANGES,
    T_PARAMETERS,
    Settings,
    _dots,
    _panels,
    run,
    sensitivity_scale,
)

# Small samples: the job's logic, not its statistics.
SMALL = Settings(n=300, n_parameter=100, n_shell=1000, n_shell_parameter=500,
                 n_sensitivity=400, n_times=101)
# Every backward figure of Table 3's ranges (their sets give its backward half), one of
# the fixed-parameter figures per plane.
FIGS = (4, 7, 9, 11, 13, 15, 17)


@pytest.fixture(scope="module")
def job(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("paper")
    # Two workers: the work units and their results cross process boundaries.
    report = run(out, SMALL, figures=FIGS, jobs=2, progress=False)
    return out, report


def test_files(job):
    out, report = job
    expected = {f.filename for f in FIGURES if f.number in FIGS}
    assert {p.name for p in out.glob("*.png")} == expected
    for name in expected:
        assert (out / name).stat().st_size > 20_000  # not blank
    assert json.loads((out / "report.json").read_text()) == report
    md = (out / "report.md").read_text()
    for name in expected:
        assert f"]({name})" in md
    assert "does not hold" in md or "holds" in md
    # The agreement table counts the misclassified shell states; the tube checks (100 %
    # for an exact set) are in the JSON and summarized in one line.
    assert "| figure | set | shell | misclassified | gap | degree | segments |" in md
    assert "| tube |" not in md and "worst" in md
    row = report["figures"][0]["sets"][0]
    assert f"{row['shell_misclassified']} of {row['n_shell']}" in md
    # Table 3 raw and scaled, and a ranking from each.
    assert "d_H raw | d_H scaled |" in md and "raw: " in md and "scaled: " in md


def test_report_keys(job):
    _, report = job
    assert set(report) == {"settings", "eigenvalues", "figures", "agreement", "timing",
                           "sensitivity", "notes"}
    assert [f["figure"] for f in report["figures"]] == list(FIGS)
    assert report["settings"]["n"] == SMALL.n and report["settings"]["jobs"] == 2
    for key in ("koopman_route_s", "koopman_route_cpu_s", "time_domain_route_s",
                "time_domain_route_cpu_s", "truth_s", "render_s", "total_s"):
        assert report["timing"][key] > 0


def test_eigenvalues(job):
    ev = job[1]["eigenvalues"]
    assert np.ravel(ev["table2"]) == pytest.approx([-2.441, 48.34, -0.2863, 3.414], abs=5e-3)
    assert ev["printed_in_paper"] == [[-2.935, 53.007], [-0.287, 3.355]]
    assert np.ravel(ev["printed_A"]) == pytest.approx([-2.936, 53.04, -0.2863, 3.414],
                                                      abs=5e-3)
    assert ev["Mus_implied_mean"] == pytest.approx(49.8, abs=0.05)
    assert ev["max_difference_table2_vs_printed"] > 4.0  # not Table 2's eigenvalues


def test_fixed_parameter_sets_agree_with_truth(job):
    figures = job[1]["figures"]
    fixed = [r for f in figures if f["parameter"] is None for r in f["sets"]]
    assert [r["t"] for r in fixed] == [0.1, 0.3, 0.5] * 2
    for r in fixed:
        assert r["shell_agreement"] == 1.0 - r["shell_misclassified"] / r["n_shell"]
        assert r["n_shell"] == SMALL.n_shell
        assert r["shell_agreement"] >= 0.99
        assert r["tube_inside"] >= 0.99
        assert r["contour_inside"] >= 0.99
        assert 0 < r["contour_gap"] < 0.2
    varied = next(f for f in figures if f["figure"] == 9)
    assert [r["params"] for r in varied["sets"]] == [{"Ks1": 4000.0}, {"Ks1": 5700.0},
                                                     {"Ks1": 7000.0}]
    assert all(r["shell_agreement"] >= 0.98 for r in varied["sets"])
    assert job[1]["agreement"]["shell_agreement"]["worst_fixed_parameters"] >= 0.99


def test_sensitivity(job):
    sens = job[1]["sensitivity"]
    for direction in ("forward", "backward"):
        rows = sens[direction]["rows"]
        assert [r["parameter"] for r in rows] == list(RANGES)
        assert all(math.isfinite(r["hausdorff"]) and r["hausdorff"] > 0 for r in rows)
        assert sorted(sens[direction]["ranking"]) == sorted(RANGES)
        assert sens[direction]["dominant"][0] == sens[direction]["ranking"][0]
        assert isinstance(sens[direction]["claim_holds"], bool)
        # Only the backward figures of the ranges were all made.
        assert (sens[direction]["time_domain_ranking"] is None) == (direction == "forward")
        # Raw and scaled distances, each ranked: x2 divided by the body mode's |λ|.
        assert sorted(sens[direction]["ranking_scaled"]) == sorted(RANGES)
        for r in rows:
            assert r["scale"] == pytest.approx([1.0, abs(-0.2863 + 3.414j)], rel=1e-3)
            # x1 kept, x2 divided by 3.43: the scaled distance lies between d/3.43 and d.
            assert r["hausdorff"] / 3.43 <= r["hausdorff_scaled"] <= r["hausdorff"] * 1.0001
        # Only the figures made (backward) give a time-domain cross-check.
        for key in ("hausdorff", "hausdorff_scaled"):
            cross = {r["parameter"]: r["time_domain_" + key] for r in rows}
            if direction == "backward":
                assert cross["Ks1"] == pytest.approx(rows[0][key], rel=0.5)
                assert all(v is not None for v in cross.values())
            else:
                assert all(v is None for v in cross.values())
    for suffix in ("", "_scaled"):
        assert sens["claim_holds" + suffix] == (sens["forward"]["claim_holds" + suffix]
                                                and sens["backward"]["claim_holds" + suffix])
    assert sens["conclusion"]


def test_table3_from_the_figures_sets_is_sensitivity(job):
    """The backward half came from the figures' sets, the forward half from `sensitivity`.

    Both must give `koopreach.sensitivity`'s table: the same fits and samples,
    equal up to the rounding of BLAS on other thread counts (measured 4e-9
    relative; the workers run one BLAS thread).
    """
    rows = job[1]["sensitivity"]
    assert rows["backward"]["source"] == "figures"  # all its figures 8-17 were made
    assert rows["forward"]["source"] == "sensitivity"
    for direction in ("forward", "backward"):
        ref = sensitivity(quarter_car(), Ball(CENTER, RADIUS), T_PARAMETERS, RANGES,
                          direction=direction, n_samples=SMALL.n_sensitivity, progress=False,
                          scale=sensitivity_scale())
        for got, want in zip(rows[direction]["rows"], ref, strict=True):
            for key in ("hausdorff_lower", "hausdorff_upper", "hausdorff_scaled"):
                assert got[key] == pytest.approx(want[key], rel=1e-6), (direction, key)


def test_table3_falls_back_to_sensitivity_without_a_complete_group(monkeypatch):
    """A direction without the group of all its figures 8-17 calls `sensitivity` (stubbed)."""
    import koopreach.paper as paper

    calls = []
    monkeypatch.setattr(paper, "sensitivity", lambda *a, **k: calls.append(k["direction"]) or [])
    rows = [{"parameter": p} for p in RANGES]
    results = [{"direction": "forward", "table3": None},  # some of its figures: no table
               {"direction": "backward", "table3": rows}]
    assert paper._table3("backward", results, SMALL, None, False) == {"rows": rows,
                                                                      "source": "figures"}
    assert calls == []
    assert paper._table3("forward", results, SMALL, None, False)["source"] == "sensitivity"
    assert calls == ["forward"]


def _command() -> list[str]:
    script = Path(sys.executable).with_name("koopreach")
    found = str(script) if script.exists() else shutil.which("koopreach")
    assert found, "the koopreach console script is not installed"
    return [found]


def test_console_script_help():
    done = subprocess.run([*_command(), "paper", "--help"], capture_output=True, text=True,
                          timeout=60, check=True)
    for option in ("--out", "--n", "--quick", "--figures", "--jobs"):
        assert option in done.stdout


@pytest.mark.parametrize("argv", [["paper"], ["paper", "--out", "x", "--bogus"],
                                  ["paper", "--out", "x", "--figures", "3"],
                                  ["paper", "--out", "x", "--n", "5"], ["nonsense"]])
def test_bad_arguments_are_argparse_errors(argv, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    assert "usage: koopreach" in capsys.readouterr().err


def test_run_validates(tmp_path):
    with pytest.raises(ValueError, match="figures"):
        run(tmp_path, SMALL, figures=[18])
    with pytest.raises(ValueError, match="jobs"):
        run(tmp_path, SMALL, jobs=0)
    with pytest.raises(ValueError, match="n must be"):
        Settings.for_run(5)


def _thin_slanted_ellipses(k: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """k thin ellipses along the line x4 = -60 x3 (as on the wheel plane): boundary curves
    (m, 2) and states strictly inside (n, 4), the plane being coordinates 2 and 3."""
    rng = np.random.default_rng(7)
    angle = np.linspace(0.0, 2.0 * np.pi, 400)
    curves, ends = [], []
    for i in range(k):
        # Ellipse in (u, w): semi-axes 0.3 m along, 1 m/s across, then slanted.
        u, w = 0.3 * np.cos(angle), 1.0 * np.sin(angle)
        curves.append(np.column_stack([u + 0.1 * i, -60.0 * u + w + i]))
        r = np.sqrt(rng.uniform(0.0, 0.95, 300))
        t = rng.uniform(0.0, 2.0 * np.pi, 300)
        pu, pw = 0.3 * r * np.cos(t), r * np.sin(t)
        X = np.zeros((300, 4))
        X[:, 2], X[:, 3] = pu + 0.1 * i, -60.0 * pu + pw + i
        ends.append(X)
    return curves, ends


def test_dots_share_their_curves_colour_and_the_legend_shows_both():
    curves, ends = _thin_slanted_ellipses(3)
    ax = Figure().add_subplot()
    lines = [ax.plot(c[:, 0], c[:, 1], color=color, linewidth=1.8, label=f"set {i}")[0]
             for i, (c, color) in enumerate(zip(curves, ("tab:orange", "tab:green",
                                                         "tab:purple"), strict=True))]
    handles = _dots(ax, lines, ends, [2, 3])
    assert len(ax.collections) == 3 and len(handles) == 3
    for line, dots, handle, end in zip(lines, ax.collections, handles, ends, strict=True):
        np.testing.assert_array_equal(dots.get_offsets(), end[:, [2, 3]])
        assert same_color(dots.get_facecolor()[0][:3], line.get_color())
        assert handle.get_label() == line.get_label() and handle.get_marker() == "o"
        assert same_color(handle.get_color(), line.get_color())
        assert same_color(handle.get_markerfacecolor(), line.get_color())


@pytest.mark.parametrize("shear", [True, False])
def test_panels_draw_each_set_alone(shear):
    curves, ends = _thin_slanted_ellipses(3)
    fig = Figure()
    source = Figure().add_subplot()
    lines = [source.plot(c[:, 0], c[:, 1], color=color, label=f"set {i}")[0]
             for i, (c, color) in enumerate(zip(curves, ("r", "g", "b"), strict=True))]
    _panels(fig, lines, ends, [2, 3], shear)
    panels = fig.axes
    assert len(panels) == 3
    for ax, line, end in zip(panels, lines, ends, strict=True):
        (curve,) = ax.lines
        (dots,) = ax.collections
        assert same_color(curve.get_color(), line.get_color())
        assert ax.get_title() == line.get_label()
        xy, pts = np.asarray(curve.get_xydata()), np.asarray(dots.get_offsets())
        # Inside stays inside: every state strictly inside its curve before is inside after.
        assert PolygonPath(xy).contains_points(pts).all()
        if shear:
            # The residual of the least-squares line is uncorrelated with x3: the slant is
            # gone, the across-width (1 m/s) is what the vertical axis shows.
            assert abs(np.corrcoef(pts[:, 0], pts[:, 1])[0, 1]) < 1e-9
            assert np.ptp(pts[:, 1]) < 2.0 < np.ptp(end[:, 3])
            np.testing.assert_array_equal(pts[:, 0], end[:, 2])
        else:
            np.testing.assert_array_equal(pts, end[:, [2, 3]])
    shared = panels[0].get_shared_x_axes().joined(panels[0], panels[2])
    assert shared is (not shear)
