"""The ECU's A2L: shipped and reproducible, valid for a2ltool and pya2ldb, true to the image."""

from __future__ import annotations

import shutil
import subprocess
from importlib import resources

import pytest

from calibrate.cli import main
from plant import signals
from plant.ecu.a2l import a2l_name, dumps
from plant.ecu.ecu import baseline_calibration
from plant.ecu.labels import LABELS
from plant.ecu.memory import ONLINE_LABELS, EcuMemory

MODELS = ("pc-2.0", "hd-12.7")


def shipped(model: str) -> str:
    name = a2l_name(model) + ".a2l"
    return resources.files("plant.ecu").joinpath(f"data/{name}").read_text(encoding="utf-8")


@pytest.mark.parametrize("model", MODELS)
def test_shipped_a2l_is_what_the_generator_writes(model):
    assert dumps(baseline_calibration(model)) == shipped(model)


def test_cli_writes_the_shipped_file_and_refuses_bad_input(tmp_path, capsys):
    out = tmp_path / "ecu.a2l"
    assert main(["plant", "a2l", "-o", str(out)]) == 0
    assert out.read_text(encoding="utf-8") == shipped("pc-2.0")
    assert main(["plant", "a2l", "-o", str(tmp_path / "x.a2l"), "--xcp", "localhost:99999"]) == 2
    assert "out of range" in capsys.readouterr().err
    assert not (tmp_path / "x.a2l").exists()
    assert main(["plant", "a2l", "-o", str(tmp_path / "y.a2l"), "--model", "nope"]) == 2


@pytest.mark.skipif(shutil.which("a2ltool") is None, reason="a2ltool not installed")
@pytest.mark.parametrize("model", MODELS)
def test_a2ltool_strict_check_finds_no_problem(model, tmp_path):
    path = tmp_path / "ecu.a2l"
    path.write_text(shipped(model), encoding="utf-8")
    res = subprocess.run(
        ["a2ltool", "--check", "--strict", str(path), "--show-xcp"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert "No problems found" in res.stdout
    assert "XCP on UDP/IP" in res.stdout and "port: 5555" in res.stdout


def test_pya2ldb_reads_every_label_and_signal_at_the_image_addresses(tmp_path):
    pya2l = pytest.importorskip("pya2l")
    import pya2l.model as model

    path = tmp_path / "ecu.a2l"
    path.write_text(shipped("pc-2.0"), encoding="utf-8")
    session = pya2l.import_a2l(str(path), in_memory=True)
    layout = EcuMemory(baseline_calibration("pc-2.0")).layout
    chars = {c.name: c for c in session.query(model.Characteristic).all()}
    assert set(chars) == {s.name for s in LABELS} | set(ONLINE_LABELS)
    assert chars["FacOvr_Ena"].type == "VAL_BLK"
    for spec in LABELS:
        c = chars[spec.name]
        assert c.address == layout.by_name[spec.name].address
        assert c.type == {"value": "VALUE", "curve": "CURVE", "map": "MAP"}[spec.kind]
        assert str(getattr(c.deposit, "name", c.deposit)).endswith("_F64")
    axes = {a.name: a for a in session.query(model.AxisPts).all()}
    for name, vals in layout.axes.items():
        assert axes[name].address == layout.by_name[name].address
        assert axes[name].maxAxisPoints == vals.size
    meas = {m.name: m for m in session.query(model.Measurement).all()}
    assert set(meas) == {s.name for s in signals.SIGNALS}
    for sig in signals.SIGNALS:
        m = meas[sig.name]
        assert m.datatype == "FLOAT32_IEEE"
        assert m.ecu_address.address == layout.by_name[sig.name].address
        assert (m.lowerLimit, m.upperLimit) == (sig.low, sig.high)
    assert session.query(model.IfData).count() >= 2
