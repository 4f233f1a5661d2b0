"""The FMU commands: fmu-info, export-fmu, cosim, serve --fmu, simulate --scenario."""

from __future__ import annotations

import json

import pytest

from calibrate.cli import main
from plant.fmu.description import open_fmu
from plant.fmu.plant import served_from_args
from plant.link.client import PlantClient
from plant.link.server import PlantServer, ServerConfig
from plant.link.transport_udp import UdpServerTransport


def test_fmu_info_lists_variables(ref_fmu, capsys):
    assert main(["plant", "fmu-info", str(ref_fmu("BouncingBall"))]) == 0
    out = capsys.readouterr().out
    assert "FMI 2.0, co-simulation, model exchange" in out
    assert any(line.split()[:4] == ["h", "output", "Real", "m"] for line in out.splitlines())
    assert (
        main(["plant", "fmu-info", str(ref_fmu("VanDerPol")), "--causality", "parameter", "--json"])
        == 0
    )
    info = json.loads(capsys.readouterr().out)
    assert [v["name"] for v in info["variables"]] == ["mu"]
    assert info["default_experiment"]["stop_time"] == 20.0


def test_fmu_info_bad_file_exits_2(tmp_path, capsys):
    bad = tmp_path / "x.fmu"
    bad.write_text("not a zip")
    assert main(["plant", "fmu-info", str(bad)]) == 2
    assert "not a zip archive" in capsys.readouterr().err


def test_export_fmu_block_and_cosim_system(tmp_path, capsys):
    fmu = tmp_path / "engine.fmu"
    assert main(["plant", "export-fmu", "--block", "jt9d-engine", "-o", str(fmu), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["inputs"] == ["wf_kg_s"] and out["outputs"] == ["n1_rpm"]
    (tmp_path / "sys.toml").write_text(
        """
[system]
step_s = 0.001
stop_s = 20.0
record = ["engine.n1_rpm"]

[components.fuel]
block = "constant"
parameters = { value = 0.15 }

[components.engine]
fmu = "engine.fmu"

[[connections]]
from = "fuel.y"
to = "engine.wf_kg_s"
""",
        encoding="utf-8",
    )
    out_csv = tmp_path / "trace.csv"
    rc = main(["plant", "cosim", str(tmp_path / "sys.toml"), "--out", str(out_csv), "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["order"] == ["fuel", "engine"] and res["steps"] == 20000
    # N_ss = K_n sqrt(0.15) = 1000 rpm; after 20 s (tau 2.5 .. 1.8 s) within 0.1 %
    assert res["final"]["engine.n1_rpm"] == pytest.approx(999.6, abs=1.0)
    assert out_csv.read_text().startswith("time_s,engine.n1_rpm")
    assert main(["plant", "cosim", str(tmp_path / "sys.toml"), "--stop-s", "-1"]) == 2


def test_serve_fmu_with_its_own_layout(ref_fmu, no_thread_leak):
    plant = served_from_args(str(ref_fmu("VanDerPol")), [], ["mu=2.0"], None)
    assert plant.stream_signals == ("x0", "x1")
    server = PlantServer(
        plant, [UdpServerTransport("127.0.0.1", 0)], ServerConfig(clock="fast", max_speedup=50.0)
    )
    server.start()
    try:
        with PlantClient.connect(server.transports[0].address, timeout_s=5.0) as c:
            assert c.info["signals"] == ["x0", "x1"]
            m = c.wait_for(lambda m: m.time_s > 1.0, 20.0)
            assert abs(m.values["x0"]) <= 2.5 and m.values["x0"] != 2.0
    finally:
        server.stop()
        plant.close()


def test_serve_fmu_cli_refuses_a_bad_map(ref_fmu, capsys):
    from plant.__main__ import main as plant_main

    args = [
        "serve",
        "--fmu",
        str(ref_fmu("VanDerPol")),
        "--udp",
        "127.0.0.1:0",
        "--duration-s",
        "0.2",
    ]
    assert plant_main([*args, "--map", "nox_g_h"]) == 2
    assert "must be NAME=VALUE" in capsys.readouterr().err
    assert plant_main([*args, "--map", "nox_g_h=nope"]) == 2
    assert "unknown variable of FMU VanDerPol.fmu 'nope'" in capsys.readouterr().err
    assert plant_main([*args, "--clock", "fast", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["statistics"]["steps"] > 0


def test_simulate_scenario_fmi_speed_loop_checks_its_options(tmp_path, capsys):
    args = ["plant", "simulate", "--scenario", "fmi-speed-loop"]
    assert main([*args, "--plot", str(tmp_path / "x.jpg")]) == 2
    assert "must be a .png file" in capsys.readouterr().err
    assert main([*args, "--out", str(tmp_path / "x.txt")]) == 2
    assert "unknown trace format" in capsys.readouterr().err


def test_export_fmu_plant_cli(pc20_fmu, tmp_path, capsys):
    # the session's pc-2.0 FMU came from the same function; the CLI names its variables
    with open_fmu(pc20_fmu) as m:
        assert m.variable("speed_demand_rpm").causality == "input"
    assert main(["plant", "export-fmu", "--model", "pc-9", "-o", str(tmp_path / "x.fmu")]) == 2
    assert "unknown engine model preset" in capsys.readouterr().err
