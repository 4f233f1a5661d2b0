"""fit_responses / FittedSet: scopes, automatic choice, outliers, files, validation loop."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from calibrate import campaign as cmp
from calibrate.fitting import FittedSet, fit_responses
from calibrate.optimise.campaign import optimise_campaign, optimise_with_validation
from plant.errors import ModelError

OPS = pd.DataFrame(
    {
        "op_id": [0, 1, 2],
        "speed_rpm": [1000.0, 2000.0, 3000.0],
        "torque_nm": [50.0, 150.0, 100.0],
        "weight": [0.5, 0.3, 0.2],
    }
)


def engine(sp, tq, a, b):
    load = 1 + tq / 100 + sp / 3000
    return load * (1 + 0.05 * (a - 0.4) ** 2 + 0.02 * b), load * 10 * np.exp(a - b)


def frame(n_per_op=15, seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    pid = 0
    for op in OPS.itertuples():
        for a, b in rng.uniform(size=(n_per_op, 2)):
            fuel, nox = engine(op.speed_rpm, op.torque_nm, a, b)
            rows.append(
                {
                    "point_id": pid,
                    "op_id": op.op_id,
                    "status": "done",
                    "speed_rpm": op.speed_rpm,
                    "torque_nm": op.torque_nm,
                    "a": a,
                    "b": b,
                    "fuel_kg_h": fuel,
                    "nox_g_h": nox,
                }
            )
            pid += 1
    return pd.DataFrame(rows)


@pytest.mark.parametrize("scope", ["local", "global"])
def test_scopes_predict_known_engine(scope):
    fs = fit_responses(
        frame(),
        ["a", "b"],
        ["fuel_kg_h", "nox_g_h"],
        {"type": "auto", "scope": scope},
        transforms={"nox_g_h": "log"},
        operating_points=OPS,
        kfold=False,
    )
    q = pd.DataFrame(
        {
            "op_id": [0, 1, 2],
            "speed_rpm": OPS.speed_rpm,
            "torque_nm": OPS.torque_nm,
            "a": [0.3, 0.5, 0.7],
            "b": [0.2, 0.6, 0.4],
        }
    )
    pred = fs.predict(q)
    fuel, nox = engine(
        q.speed_rpm.to_numpy(), q.torque_nm.to_numpy(), q.a.to_numpy(), q.b.to_numpy()
    )
    np.testing.assert_allclose(pred["fuel_kg_h"], fuel, rtol=5e-3)
    np.testing.assert_allclose(pred["nox_g_h"], nox, rtol=2e-2)
    assert (pred["nox_g_h_sd"] >= 0).all()
    fit = fs.responses["fuel_kg_h"]
    assert fit.scope == scope
    assert set(fit.models) == ({"global"} if scope == "global" else {0, 1, 2})
    assert fit.inputs[:2] == (["speed_rpm", "torque_nm"] if scope == "global" else ["a", "b"])
    assert set(fit.scores) == {"gp", "poly", "rbf"}
    pp = fs.point_predictor(1)(np.array([[0.5, 0.6]]))
    assert pp["fuel_kg_h"][0][0] == pytest.approx(pred["fuel_kg_h"][1], rel=1e-9)


def test_fitted_set_round_trip(tmp_path):
    data = frame()
    data.loc[3, "status"] = "infeasible"
    data.loc[4, "status"] = "unstable"
    fs = fit_responses(
        data,
        ["a", "b"],
        ["fuel_kg_h", "nox_g_h"],
        {"scope": "local"},
        operating_points=OPS,
        kfold=False,
        meta={"campaign": "x"},
    )
    assert fs.hulls is not None and fs.feasibility is not None
    fs.save(tmp_path / "m")
    fs.save(tmp_path / "m")  # replacing an existing directory works
    again = FittedSet.load(tmp_path / "m")
    q = data.iloc[:20]
    pd.testing.assert_frame_equal(fs.predict(q), again.predict(q))
    np.testing.assert_array_equal(fs.hulls(q), again.hulls(q))
    np.testing.assert_allclose(
        fs.feasibility.predict_proba(q[["speed_rpm", "torque_nm", "a", "b"]]),
        again.feasibility.predict_proba(q[["speed_rpm", "torque_nm", "a", "b"]]),
    )
    assert again.meta == {"campaign": "x"}
    assert again.quality_table()[0]["loo_rmse"] == fs.quality_table()[0]["loo_rmse"]


def test_outlier_excluded_and_reported():
    data = frame(20)
    data.loc[7, "fuel_kg_h"] += 1.0
    fs = fit_responses(
        data,
        ["a", "b"],
        ["fuel_kg_h"],
        {"type": "poly", "scope": "local", "exclude_outliers": True},
        operating_points=OPS,
        kfold=False,
    )
    q = fs.responses["fuel_kg_h"].quality
    assert q.excluded == [7]
    assert q.n == 59
    assert fs.responses["fuel_kg_h"].models[0].y_train_.size == 19


def test_missing_response_and_nan_messages():
    with pytest.raises(ModelError, match=r"soot_g_h.*not in the measured data"):
        fit_responses(frame(), ["a", "b"], ["soot_g_h"])
    bad = frame()
    bad.loc[5, "a"] = np.nan
    with pytest.raises(ModelError, match=r"point ids 5\b.*\ba\b"):
        fit_responses(bad, ["a", "b"], ["fuel_kg_h"])


CAMP = """
[campaign]
name = "loop"
seed = 1
[factors.soi_deg]
low = 0.0
high = 1.0
[factors.egr_pct]
low = 0.0
high = 1.0
[[operating_points]]
speed_rpm = 1000.0
torque_nm = 50.0
weight = 0.5
[[operating_points]]
speed_rpm = 2000.0
torque_nm = 150.0
weight = 0.3
[[operating_points]]
speed_rpm = 3000.0
torque_nm = 100.0
weight = 0.2
[responses]
signals = ["fuel_kg_h", "nox_g_h"]
transform = { nox_g_h = "log" }
[model]
type = "poly"
scope = "local"
options = { poly = { order = 1 } }
[optimisation]
objective = "fuel_kg_h"
budget = { nox_g_h = 25.0 }
starts = 3
"""


def test_validation_loop_removes_model_error():
    # a deliberately poor (linear) model: the first optimum misses the budget, the measured
    # validation points and the back-off fix it
    camp = cmp.loads(CAMP)
    data = frame(12).rename(columns={"a": "soi_deg", "b": "egr_pct"})

    def measure(settings):
        out = settings.copy()
        fuel, nox = engine(
            out.speed_rpm.to_numpy(),
            out.torque_nm.to_numpy(),
            out.soi_deg.to_numpy(),
            out.egr_pct.to_numpy(),
        )
        return out.assign(status="done", fuel_kg_h=fuel, nox_g_h=nox)

    opt, data2, hist = optimise_with_validation(
        data, camp, measure, rounds=4, maps=True, operating_points=OPS
    )
    assert hist[-1].validated
    assert hist[-1].measured["nox_g_h"] <= 25.0
    assert len(data2) == len(data) + 3 * (len(hist) - 1)
    assert opt.maps and opt.maps[0].values.shape == (6, 6)
    single = optimise_campaign(
        fit_responses(
            data,
            ["soi_deg", "egr_pct"],
            ["fuel_kg_h", "nox_g_h"],
            camp.model,
            transforms=camp.responses.transform,
            operating_points=OPS,
            kfold=False,
        ),
        camp,
        pareto=False,
        maps=False,
    )
    assert single.cycle.totals["nox_g_h"] == pytest.approx(25.0, rel=1e-5)


def test_classifier_uses_last_safe_settings_of_infeasible_points():
    data = frame(15)
    data["boundary_a"] = np.nan
    data["boundary_b"] = np.nan
    bad = data.index[:4]
    data.loc[bad, "status"] = "infeasible"
    data.loc[bad, "boundary_a"] = 0.5
    data.loc[bad, "boundary_b"] = 0.5
    fs = fit_responses(
        data,
        ["a", "b"],
        ["fuel_kg_h"],
        {"type": "poly", "scope": "local"},
        operating_points=OPS,
        kfold=False,
    )
    y = fs.feasibility.y_train_
    assert y.size == len(data) + 4
    assert int((~y).sum()) == 4 and int(y.sum()) == len(data)


def test_local_fit_names_the_operating_point_with_too_few_points() -> None:
    """A local model that cannot be fitted says which operating point and how many points."""
    import numpy as np
    import pandas as pd
    import pytest

    from calibrate.campaign import ModelSection
    from calibrate.fitting import fit_responses
    from plant.errors import ModelError

    rng = np.random.default_rng(0)
    rows = []
    for op, (n, speed, torque) in enumerate([(20, 1500.0, 80.0), (3, 2250.0, 250.0)]):
        for _ in range(n):
            a, b = rng.uniform(0, 1, 2)
            rows.append(
                {
                    "op_id": op,
                    "speed_rpm": speed,
                    "torque_nm": torque,
                    "status": "done",
                    "a_x": a,
                    "b_x": b,
                    "y": a + b * b,
                }
            )
    frame = pd.DataFrame(rows)
    with pytest.raises(ModelError, match=r"operating point 1 \(2250 rpm, 250 Nm, 3 measured"):
        fit_responses(frame, ["a_x", "b_x"], ["y"], ModelSection(type="gp", scope="local"))
