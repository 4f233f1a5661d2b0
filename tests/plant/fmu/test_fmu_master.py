"""The co-simulation master: ordering, algebraic loops, units, the TOML system, Reference FMUs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant.errors import ConfigError
from plant.fmu.blocks import make_block
from plant.fmu.description import open_fmu
from plant.fmu.errors import FmuConnectionError
from plant.fmu.master import Connection, FmuComponent, Master, load_system


def _blocks(**kinds):
    return {n: make_block(k, n, **p) for n, (k, p) in kinds.items()}


def test_chain_of_blocks_matches_the_exact_solution():
    comps = _blocks(
        src=("step", {"t_s": 0.0, "before": 0.0, "after": 2.0}), lag=("lag", {"tau_s": 0.5})
    )
    with Master(comps, [Connection("src.y", "lag.u")], 0.01) as m:
        r = m.run(2.0)
    assert m.order == ["src", "lag"] and m.delayed == []
    assert r["time_s"][-1] == pytest.approx(2.0)
    # src comes first (Gauss-Seidel): the lag sees 2.0 from the first step on
    np.testing.assert_allclose(r["lag.y"], 2.0 * (1.0 - np.exp(-r["time_s"] / 0.5)), atol=1e-12)


def test_cycle_is_opened_at_the_first_declared_and_reported():
    comps = _blocks(a=("lag", {"tau_s": 1.0}), b=("lag", {"tau_s": 1.0}))
    m = Master(comps, [Connection("a.y", "b.u"), Connection("b.y", "a.u")], 0.1)
    assert m.order == ["a", "b"]
    assert [(c.src, c.dst) for c in m.delayed] == [("b.y", "a.u")]
    m = Master(comps, [Connection("a.y", "b.u"), Connection("b.y", "a.u")], 0.1, order=["b", "a"])
    assert [(c.src, c.dst) for c in m.delayed] == [("a.y", "b.u")]
    with pytest.raises(FmuConnectionError, match="must name every component once"):
        Master(comps, [], 0.1, order=["a"])


def test_algebraic_loop_is_refused_with_the_loop_named():
    comps = _blocks(g1=("gain", {"k": 0.5}), g2=("gain", {"k": 0.5}))
    loop = [Connection("g1.y", "g2.u"), Connection("g2.y", "g1.u")]
    with pytest.raises(
        FmuConnectionError, match=r"algebraic loop: g1\.y -> g2\.u -> g2\.y -> g1\.u -> g1\.y"
    ):
        Master(comps, loop, 0.1)
    # marked delay = true: accepted, that connection runs one step late
    m = Master(comps, [loop[0], Connection("g2.y", "g1.u", delay=True)], 0.1)
    assert [c.dst for c in m.delayed] == ["g1.u"]
    # a component with state in the loop is no algebraic loop
    comps = _blocks(g=("gain", {"k": -1.0}), lag=("lag", {"tau_s": 0.2}))
    Master(comps, [Connection("g.y", "lag.u"), Connection("lag.y", "g.u")], 0.1)


def test_connection_errors_name_port_and_reason():
    comps = _blocks(e=("jt9d-engine", {}), s=("speed-sensor", {}), a=("fuel-actuator", {}))
    with pytest.raises(FmuConnectionError, match=r"unit 'rpm' does not match 'kg/s'"):
        Master(comps, [Connection("e.n1_rpm", "e.wf_kg_s")], 1e-3)
    with pytest.raises(FmuConnectionError, match="'e' has no output 'speed'; outputs: n1_rpm"):
        Master(comps, [Connection("e.speed", "s.n1_actual_rpm")], 1e-3)
    with pytest.raises(FmuConnectionError, match="no component 'x'"):
        Master(comps, [Connection("x.y", "s.n1_actual_rpm")], 1e-3)
    with pytest.raises(FmuConnectionError, match="connected twice"):
        Master(comps, [Connection("e.n1_rpm", "s.n1_actual_rpm")] * 2, 1e-3)
    with pytest.raises(FmuConnectionError, match=r"must be COMPONENT\.PORT"):
        Master(comps, [Connection("e", "s.n1_actual_rpm")], 1e-3)


def test_reference_fmus_under_the_master(ref_fmu, ref_result):
    calls: list[str] = []
    comps = {
        "vdp": FmuComponent(
            open_fmu(ref_fmu("VanDerPol")), "vdp", call_logger=calls.append, owns_model=True
        ),
        "gain": make_block("gain", "gain", k=2.0),
    }
    with Master(comps, [Connection("vdp.x0", "gain.u")], 0.01) as m:
        r = m.run(20.0)
    ref = ref_result("VanDerPol")
    np.testing.assert_allclose(r["vdp.x0"], ref["x0"], atol=1e-12)
    np.testing.assert_allclose(r["gain.y"], 2.0 * ref["x0"], atol=1e-12)
    steps = [c for c in calls if c.startswith("fmi2DoStep")]
    assert len(steps) == 2000
    assert "currentCommunicationPoint=19.99" in steps[-1]
    assert calls[-1].startswith("fmi2FreeInstance")


def test_system_toml_runs_fmus_and_blocks(tmp_path, ref_fmu):
    (tmp_path / "sys.toml").write_text(
        f'''
[system]
step_s = 0.1
stop_s = 10.0
record = ["dq.x", "lag.y"]

[components.dq]
fmu = "{ref_fmu("Dahlquist")}"
start = {{ k = 0.5 }}

[components.lag]
block = "lag"
parameters = {{ tau_s = 1e-3 }}

[[connections]]
from = "dq.x"
to = "lag.u"
''',
        encoding="utf-8",
    )
    system = load_system(tmp_path / "sys.toml")
    with system.master as m:
        r = m.run(system.stop_s, record=system.record)
    # Euler at 0.1 s with k = 0.5: x_n = 0.95^n
    np.testing.assert_allclose(r["dq.x"], 0.95 ** np.arange(101), rtol=1e-12)
    assert r["lag.y"][-1] == pytest.approx(r["dq.x"][-1], rel=1e-6)


def test_system_toml_collects_every_problem(tmp_path):
    (tmp_path / "bad.toml").write_text(
        """
[system]
step_s = -1
speed = 3

[components.a]
block = "no-such-block"

[components.b]
fmu = "missing.fmu"

[components.c]
block = "lag"
fmu = "x.fmu"
""",
        encoding="utf-8",
    )
    with pytest.raises(ConfigError) as exc:
        load_system(tmp_path / "bad.toml")
    text = "\n".join(exc.value.problems)
    assert "unknown key 'speed'" in text
    assert "step_s: a positive number is needed" in text
    assert "unknown block 'no-such-block'" in text
    assert "missing.fmu: no such file" in text
    assert "exactly one of fmu" in text
    assert len(exc.value.problems) == 5


def test_unconnected_inputs_are_set_from_outside():
    comps = _blocks(lag=("lag", {"tau_s": 0.1}))
    with Master(comps, [], 0.01) as m:
        m.set("lag.u", 3.0)
        m.run(1.0)
        assert m.get("lag.y") == pytest.approx(3.0 * (1 - math.exp(-10.0)), rel=1e-9)
        with pytest.raises(FmuConnectionError, match="no input"):
            m.set("lag.v", 1.0)
