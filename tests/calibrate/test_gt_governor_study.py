"""The gas turbine's transient DoE (issue 16 item 7) on the shared transient-DoE path:
governor gains as factors, the load-steps scenario per point, labels exported and loaded back."""

from __future__ import annotations

from pathlib import Path

import pytest

from calibrate import transient
from plant.ecu.formats import load_file
from plant.gasturbine.controller import settings_from_labels

STUDY = Path(__file__).parents[2] / "calibrate/examples/transient/gt-governor-gains.toml"


def test_governor_gain_study_settles_faster_than_the_reference_gains(tmp_path):
    text = STUDY.read_text().replace("points = 16", "points = 10")
    study = transient.loads(text, source=str(STUDY))
    res = transient.run_study(study, out_dir=tmp_path)
    assert res.verified
    best, measured = res.best, res.measured
    assert 20.0 <= best["gov_kp"] <= 60.0 and 10.0 <= best["gov_ki"] <= 40.0
    assert measured["dip_pct"] <= 3.6 and measured["overshoot_pct"] <= 5.6
    assert measured["settle_s"] < 5.0  # the reference gains 40 / 30 take 5.1 s
    cal = load_file(next(tmp_path.glob("*.dcm")))
    s = settings_from_labels({n: cal.value(n) for n in cal.names()})
    assert s.kp == pytest.approx(best["gov_kp"]) and s.ki == pytest.approx(best["gov_ki"])


def test_labels_must_be_the_controllers():
    from plant.errors import ConfigError

    with pytest.raises(ConfigError, match="none of the gas-turbine controller labels"):
        settings_from_labels({"SOI_Main_KF": 1.0})
