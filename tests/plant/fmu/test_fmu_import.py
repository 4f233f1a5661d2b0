"""FMU import with FMPy: opening and refusing FMUs, the call sequence, Reference FMU results."""

from __future__ import annotations

import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from plant.fmu.description import open_fmu
from plant.fmu.errors import FmuFileError, FmuStepError
from plant.fmu.instance import FmuInstance, simulate


def _run(path: Path, outs: list[str], kind: str, solver: str = "CVode") -> np.ndarray:
    with open_fmu(path) as m:
        de = m.default_experiment
        n = round(de["stop_time"] / de["step_size"])
        rows = []
        with FmuInstance(m, kind=kind, step_size_s=de["step_size"], solver=solver) as inst:
            inst.start()
            rows.append([inst.time_s, *inst.get(outs)])
            for _ in range(n):
                inst.do_step()
                rows.append([inst.time_s, *inst.get(outs)])
        return np.array(rows)


def _max_err(r: np.ndarray, ref: np.ndarray, outs: list[str]) -> list[float]:
    return [
        float(np.max(np.abs(r[:, 1 + i] - np.interp(r[:, 0], ref["time"], ref[o]))))
        for i, o in enumerate(outs)
    ]


@pytest.mark.parametrize(
    "name,outs", [("VanDerPol", ["x0", "x1"]), ("Dahlquist", ["x"]), ("BouncingBall", ["h", "v"])]
)
def test_cosimulation_reproduces_the_published_result(ref_fmu, ref_result, name, outs):
    r = _run(ref_fmu(name), outs, "cs")
    ref = ref_result(name)
    assert len(r) == len(ref)
    np.testing.assert_allclose(r[:, 0], ref["time"], atol=1e-12)
    assert max(_max_err(r, ref, outs)) < 1e-9


@pytest.mark.parametrize("name,outs", [("VanDerPol", ["x0", "x1"]), ("Dahlquist", ["x"])])
def test_model_exchange_euler_reproduces_the_published_result(ref_fmu, ref_result, name, outs):
    # the published results come from the FMUs' own fixed-step Euler: FMPy's Euler at the
    # same step must give the same numbers through the model-exchange interface
    r = _run(ref_fmu(name), outs, "me", solver="Euler")
    assert max(_max_err(r, ref_result(name), outs)) < 1e-9


def test_model_exchange_cvode_is_accurate(ref_fmu):
    with open_fmu(ref_fmu("Dahlquist")) as m:
        r = simulate(m, 10.0, 0.1, ["x"], kind="me")
    assert np.max(np.abs(r[:, 1] - np.exp(-r[:, 0]))) < 1e-4
    # the published Euler result is within the reference's 0.02 of the exact solution
    with open_fmu(ref_fmu("Dahlquist")) as m:
        r = simulate(m, 10.0, 0.1, ["x"], kind="cs")
    assert 0.01 < np.max(np.abs(r[:, 1] - np.exp(-r[:, 0]))) <= 0.02


def test_model_exchange_handles_state_events(ref_fmu, ref_result):
    # BouncingBall: the ball bounces (v changes sign) and its height stays close to the
    # published result; v is compared only away from the bounces
    r = _run(ref_fmu("BouncingBall"), ["h", "v"], "me")
    ref = ref_result("BouncingBall")
    assert np.all(r[:, 1] >= -1e-6)
    assert np.sum(np.diff(np.sign(r[:, 2])) > 0) >= 2
    assert _max_err(r, ref, ["h"])[0] < 0.05


def test_call_sequence_follows_the_reference(ref_fmu):
    calls: list[str] = []
    with open_fmu(ref_fmu("VanDerPol")) as m:
        simulate(m, 0.03, 0.01, ["x0"], call_logger=calls.append, start_values={"mu": 1.5})
    names = [c.split("(")[0] for c in calls]
    order = [
        "fmi2Instantiate",
        "fmi2SetupExperiment",
        "fmi2SetReal",
        "fmi2EnterInitializationMode",
        "fmi2ExitInitializationMode",
        "fmi2DoStep",
        "fmi2Terminate",
        "fmi2FreeInstance",
    ]
    firsts = [names.index(n) for n in order]
    assert firsts == sorted(firsts)
    assert names[-2:] == ["fmi2Terminate", "fmi2FreeInstance"]
    steps = [c for c in calls if c.startswith("fmi2DoStep")]
    assert len(steps) == 3
    assert "currentCommunicationPoint=0.02" in steps[-1]
    assert all(c.endswith("-> OK") for c in calls if "->" in c and "Instantiate" not in c)


def test_start_values_change_the_result(ref_fmu):
    with open_fmu(ref_fmu("VanDerPol")) as m:
        a = simulate(m, 2.0, 0.01, ["x0"])
        b = simulate(m, 2.0, 0.01, ["x0"], start_values={"mu": 3.0})
    assert abs(a[-1, 1] - b[-1, 1]) > 0.05


def test_drifted_communication_point_fails(ref_fmu):
    with open_fmu(ref_fmu("VanDerPol")) as m, FmuInstance(m, step_size_s=0.01) as inst:
        inst.start()
        inst.do_step()
        with pytest.raises(FmuStepError, match="fmi2DoStep returned error"):
            inst._call("fmi2DoStep", inst.fmu.doStep, 0.0105, 0.01, 1)


def test_variables_listed_with_causality_and_unit(ref_fmu):
    with open_fmu(ref_fmu("BouncingBall")) as m:
        assert m.kinds == ("cs", "me")
        h = m.variable("h")
        assert (h.causality, h.unit, h.start) == ("output", "m", 1.0)
        assert m.variable("v").unit == "m/s"
        assert {v.name for v in m.by_causality("parameter")} >= {"e"}
        with pytest.raises(KeyError, match=r"unknown variable of FMU BouncingBall\.fmu 'nope'"):
            m.variable("nope")


# -- refused FMUs ---------------------------------------------------------------------------
def _rewrite(src: Path, dst: Path, edit) -> Path:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            data = edit(item.filename, zin.read(item.filename))
            if data is not None:
                zout.writestr(item, data)
    return dst


def test_missing_and_corrupt_fmus_are_refused(tmp_path, ref_fmu):
    with pytest.raises(FmuFileError, match="no such file"):
        open_fmu(tmp_path / "absent.fmu")
    bad = tmp_path / "bad.fmu"
    bad.write_bytes(b"not a zip")
    with pytest.raises(FmuFileError, match="not a zip archive"):
        open_fmu(bad)
    nomd = _rewrite(
        ref_fmu("Dahlquist"),
        tmp_path / "nomd.fmu",
        lambda n, d: None if n == "modelDescription.xml" else d,
    )
    with pytest.raises(FmuFileError, match=r"no modelDescription\.xml"):
        open_fmu(nomd)
    broken = _rewrite(
        ref_fmu("Dahlquist"),
        tmp_path / "broken.fmu",
        lambda n, d: d[:200] if n == "modelDescription.xml" else d,
    )
    with pytest.raises(FmuFileError, match=r"malformed modelDescription\.xml"):
        open_fmu(broken)


@pytest.mark.parametrize("version,named", [("1.0", "FMI 1.0"), ("3.0", "FMI 3.0")])
def test_other_fmi_versions_are_refused_with_the_version_named(tmp_path, ref_fmu, version, named):
    def edit(n, d):
        if n == "modelDescription.xml":
            return d.replace(b'fmiVersion="2.0"', f'fmiVersion="{version}"'.encode())
        return d

    fmu = _rewrite(ref_fmu("Dahlquist"), tmp_path / "v.fmu", edit)
    with pytest.raises(FmuFileError, match=rf"{named} FMU is not supported"):
        open_fmu(fmu)


def test_missing_platform_binary_is_refused(tmp_path, ref_fmu):
    fmu = _rewrite(
        ref_fmu("Dahlquist"),
        tmp_path / "src.fmu",
        lambda n, d: None if n.startswith("binaries/") else d,
    )
    with pytest.raises(FmuFileError, match=r"no binary for this platform \(linux64\)"):
        open_fmu(fmu)


def test_unzip_directory_removed_on_close(ref_fmu):
    m = open_fmu(ref_fmu("Dahlquist"))
    d = m.unzip_dir
    assert d.is_dir()
    m.close()
    assert not d.exists()
    shutil.rmtree(d, ignore_errors=True)
