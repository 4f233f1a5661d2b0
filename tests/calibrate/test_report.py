"""Unit tests of :mod:`calibrate.report`: the figure functions and :class:`Report`, on small
synthetic data (the report of a real campaign is checked in ``test_run_e2e.py``)."""

from __future__ import annotations

import base64
import os
import re
import stat

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure

from calibrate import report
from calibrate.report import (
    Report,
    fig_design,
    fig_map,
    fig_measured_vs_predicted,
    fig_pareto,
    fig_slices,
    fig_validation,
)
from plant.ecu.caldata import CalibrationData

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _design(n: int = 30, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    frame = pd.DataFrame(
        {
            "soi_deg": rng.uniform(-2, 8, n),
            "egr_pct": rng.uniform(0, 50, n),
            "rail_bar": rng.uniform(600, 1600, n),
        }
    )
    frame["status"] = "done"
    frame.loc[frame["egr_pct"] > 45, "status"] = "infeasible"
    frame.loc[0, "status"] = "unstable"
    return frame


def _labels(ax) -> list[str]:
    return ax.get_legend_handles_labels()[1]


# --- figures --------------------------------------------------------------------------------
def test_fig_design_pairs_every_factor_and_marks_the_status():
    pts = _design()
    fig = fig_design(
        pts,
        ["soi_deg", "egr_pct", "rail_bar"],
        {"soi_deg": "degCA", "egr_pct": "%", "rail_bar": "bar"},
    )
    assert isinstance(fig, Figure)
    visible = [ax for ax in fig.axes if ax.get_visible()]
    assert len(visible) == 3  # the lower triangle of a 2x2 grid: 3 pairs of 3 factors
    first = visible[0]
    assert set(_labels(first)) == {"measured", "infeasible", "unstable"}
    # every point is drawn once per panel, split by status
    n = sum(len(c.get_offsets()) for c in first.collections)
    assert n == len(pts)
    infeasible = next(
        c for c, lab in zip(first.collections, _labels(first), strict=True) if lab == "infeasible"
    )
    np.testing.assert_allclose(
        infeasible.get_offsets()[:, 1], pts.loc[pts["status"] == "infeasible", "egr_pct"]
    )
    assert visible[-1].get_xlabel() == "egr_pct [%]"
    assert first.get_ylabel() == "egr_pct [%]"


def test_fig_design_without_status_or_with_one_factor():
    pts = _design().drop(columns="status")
    fig = fig_design(pts, ["soi_deg", "egr_pct"])
    ax = fig.axes[0]
    assert _labels(ax) == ["measured"]
    fig1 = fig_design(pts, ["soi_deg"])
    assert sum(p.get_height() for p in fig1.axes[0].patches) == len(pts)  # a histogram


def test_fig_measured_vs_predicted_plots_fit_loo_and_the_diagonal():
    rng = np.random.default_rng(1)
    y = rng.uniform(1, 5, 20)
    pred = y + rng.normal(0, 0.05, 20)
    loo = y + rng.normal(0, 0.2, 20)
    fig = fig_measured_vs_predicted(
        y, pred, loo, "fuel_kg_h", "kg/h", {"rmse": 0.05, "loo_rmse": 0.2}
    )
    ax = fig.axes[0]
    fit, cross = ax.collections
    np.testing.assert_allclose(fit.get_offsets(), np.column_stack([y, pred]))
    np.testing.assert_allclose(cross.get_offsets(), np.column_stack([y, loo]))
    diag = ax.lines[0].get_xydata()
    assert diag[0, 0] == diag[0, 1] == pytest.approx(min(y.min(), pred.min()))
    assert ax.get_xlabel() == "measured fuel_kg_h [kg/h]"
    assert "loo_rmse = 0.2" in ax.texts[0].get_text()
    assert _labels(ax) == ["fit", "leave-one-out"]
    no_loo = fig_measured_vs_predicted(y, pred, None, "x")
    assert len(no_loo.axes[0].collections) == 1 and not no_loo.axes[0].texts


def test_fig_slices_draws_every_response_against_every_factor():
    def predict(frame):
        return {"a": frame["x1"] ** 2 + frame["x2"], "b": 3.0 * frame["x1"] - frame["x2"]}

    opt = {"x1": 0.5, "x2": 2.0, "speed_rpm": 1500.0}
    fig = fig_slices(
        predict, opt, {"x1": (-1.0, 1.0), "x2": (0.0, 4.0)}, ["a", "b"], n=21, title="op 0"
    )
    axes = np.asarray(fig.axes).reshape(2, 2)
    x, y = axes[0, 0].lines[0].get_data()
    np.testing.assert_allclose(x, np.linspace(-1, 1, 21))
    np.testing.assert_allclose(y, x**2 + 2.0)  # x2 held at the optimum
    x, y = axes[1, 1].lines[0].get_data()
    np.testing.assert_allclose(y, 3.0 * 0.5 - np.linspace(0, 4, 21))
    # the dashed line marks the optimum's setting of the factor
    assert axes[0, 1].lines[1].get_xdata()[0] == pytest.approx(2.0)
    assert axes[1, 0].get_xlabel() == "x1" and axes[1, 0].get_ylabel() == "b"
    assert fig.texts[0].get_text() == "op 0"


def test_fig_pareto_one_front_per_operating_point_and_the_choice():
    pareto = pd.DataFrame(
        {
            "op_id": [0, 0, 0, 1, 1],
            "nox_g_h": [3.0, 1.0, 2.0, 5.0, 4.0],
            "fuel_kg_h": [1.0, 1.4, 1.2, 2.0, 2.2],
        }
    )
    chosen = pd.DataFrame({"nox_g_h": [2.0, 4.0], "fuel_kg_h": [1.2, 2.2]})
    fig = fig_pareto(pareto, chosen=chosen)
    ax = fig.axes[0]
    assert len(ax.lines) == 2
    np.testing.assert_allclose(ax.lines[0].get_xdata(), [1.0, 2.0, 3.0])  # sorted by NOx
    np.testing.assert_allclose(ax.lines[0].get_ydata(), [1.4, 1.2, 1.0])
    np.testing.assert_allclose(ax.collections[0].get_offsets(), chosen.to_numpy())
    assert _labels(ax) == ["op_id 0", "op_id 1", "chosen"]
    ungrouped = fig_pareto(pareto.drop(columns="op_id"))
    assert len(ungrouped.axes[0].lines) == 1


def test_fig_map_heatmap_and_surface_of_a_label():
    x, y = np.array([1000.0, 2000.0, 3000.0]), np.array([50.0, 100.0])
    z = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    lab = CalibrationData.map_label(
        "SOI_Main_KF",
        x,
        y,
        z,
        unit="degCA",
        x_unit="rpm",
        y_unit="Nm",
        x_name="speed_rpm",
        y_name="torque_nm",
    )
    ops = pd.DataFrame({"speed_rpm": [1500.0], "torque_nm": [80.0]})
    fig = fig_map(lab, points=ops, factor="soi_deg")
    heat = fig.axes[0]
    assert heat.get_title() == "SOI_Main_KF (soi_deg)"
    assert heat.get_xlabel() == "speed_rpm [rpm]" and heat.get_ylabel() == "torque_nm [Nm]"
    mesh = heat.collections[0]
    np.testing.assert_allclose(np.asarray(mesh.get_array()).ravel(), z.ravel())
    np.testing.assert_allclose(heat.collections[-1].get_offsets(), [[1500.0, 80.0]])
    assert any(ax.name == "3d" for ax in fig.axes)
    assert any(ax.get_ylabel() == "degCA" for ax in fig.axes)  # the colour bar


def test_fig_validation_only_channels_every_run_has():
    t = np.arange(0.0, 10.0, 0.5)
    new = pd.DataFrame({"time_s": t, "vehicle_kmh": t, "fuel_kg_h": t / 10, "nox_g_h": t})
    base = new.drop(columns="nox_g_h").assign(fuel_kg_h=t / 8)
    fig = fig_validation({"new": new, "baseline": base})
    assert [ax.get_ylabel() for ax in fig.axes] == ["vehicle_kmh", "fuel_kg_h"]
    np.testing.assert_allclose(fig.axes[1].lines[1].get_ydata(), t / 8)
    assert _labels(fig.axes[0]) == ["new", "baseline"]


# --- Report ---------------------------------------------------------------------------------
def _small_report() -> Report:
    rep = Report(title="Calibration report: <small & co>")
    rep.heading("Models")
    rep.paragraph("fuel < 5 kg/h & NOx")
    rep.table(pd.DataFrame({"response": ["fuel_kg_h"], "r2": [0.999912345]}))
    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    rep.figure("fit_fuel", fig, "measured vs predicted")
    fig2, ax2 = plt.subplots()
    ax2.bar([0, 1], [2, 3])
    rep.figure("bars", fig2)
    return rep


def test_report_html_escapes_text_and_embeds_base64_pngs():
    rep = _small_report()
    doc = rep.render()
    assert doc.startswith("<!DOCTYPE html>")
    assert "<title>Calibration report: &lt;small &amp; co&gt;</title>" in doc
    assert "<h2>Models</h2>" in doc and "<p>fuel &lt; 5 kg/h &amp; NOx</p>" in doc
    assert "<td>0.9999</td>" in doc  # float_format {:.4g}
    imgs = re.findall(r'<img alt="([^"]+)" src="data:image/png;base64,([A-Za-z0-9+/=]+)"/>', doc)
    assert [name for name, _ in imgs] == ["fit_fuel", "bars"]
    for (name, b64), (fname, data) in zip(imgs, rep.figures, strict=True):
        assert fname == f"{name}.png"
        assert base64.b64decode(b64) == data and data.startswith(PNG)
    assert "<figcaption>measured vs predicted</figcaption>" in doc
    assert doc.count("<figcaption>") == 1
    assert plt.get_fignums() == []  # figures are closed once rendered


def test_report_write_puts_html_and_pngs_in_the_directory(tmp_path):
    rep = _small_report()
    out = tmp_path / "nested" / "report"
    path = rep.write(out)
    assert path == out / "report.html"
    assert sorted(p.name for p in out.iterdir()) == ["bars.png", "fit_fuel.png", "report.html"]
    assert path.read_text(encoding="utf-8") == rep.render()
    for fname, data in rep.figures:
        assert (out / fname).read_bytes() == data
        assert stat.S_IMODE((out / fname).stat().st_mode) == 0o644
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    # writing again replaces the files, leaves no temporary files
    rep.paragraph("second version")
    rep.write(out)
    assert "second version" in path.read_text(encoding="utf-8")
    assert sorted(p.name for p in out.iterdir()) == ["bars.png", "fit_fuel.png", "report.html"]


def test_failed_write_leaves_the_old_report_and_no_temp_files(tmp_path, monkeypatch):
    out = tmp_path / "report"
    rep = _small_report()
    rep.write(out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    rep.paragraph("never written")
    real_replace = os.replace

    def failing_replace(src, dst):
        if str(dst).endswith("report.html"):
            raise OSError(28, "No space left on device")
        return real_replace(src, dst)

    monkeypatch.setattr(report.os, "replace", failing_replace)
    with pytest.raises(OSError, match="No space left"):
        rep.write(out)
    after = {p.name: p.read_bytes() for p in out.iterdir()}
    assert after == before  # the old report.html is intact, nothing half-written remains
    assert not [p for p in out.iterdir() if p.name.startswith(".")]
