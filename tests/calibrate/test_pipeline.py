"""``calibrate run`` is the pipeline's stages in-process: one campaign load, no stage subprocess.

Re-runs the finished small run (fixture ``small_run``) in-process on the in-process plant: the
bench has nothing left to measure and fit, optimise, export, validate and report are redone.
"""

from __future__ import annotations

import json
import shutil
import subprocess

import pytest

import calibrate.campaign as cmp
from calibrate import pipeline
from calibrate.cli import main
from calibrate.rundir import RunDir

pytestmark = [pytest.mark.slow, pytest.mark.network, pytest.mark.timeout(600)]


def test_run_loads_the_campaign_once_and_starts_no_subprocess(
    small_run, tmp_path, monkeypatch, capsys
):
    work = tmp_path / "again"
    shutil.copytree(small_run.directory, work)
    loads, real_loads = [], cmp.loads

    def counting_loads(text, **kw):
        loads.append(kw.get("source"))
        return real_loads(text, **kw)

    def no_subprocess(*a, **kw):
        raise AssertionError(f"calibrate run started a subprocess: {a[:1]}")

    monkeypatch.setattr(cmp, "loads", counting_loads)
    monkeypatch.setattr(subprocess, "Popen", no_subprocess)
    argv = ["run", str(small_run.campaign), "-o", str(work), "--plant", "inproc", "--json"]
    assert main(argv) == 0
    out, err = capsys.readouterr()
    summary = json.loads(out.strip().splitlines()[-1])
    assert loads == [str(small_run.campaign)]
    assert summary["complete"] is True
    assert set(summary["stages"]) == {
        "plan",
        "bench",
        "fit",
        "optimise",
        "export",
        "validate",
        "report",
    }
    assert summary["bench"]["counts"] == small_run.summary["bench"]["counts"]
    # the stages announce themselves on stderr, one line each, in order
    starts = [ln.split("]")[0][1:] for ln in err.splitlines() if ln.startswith("[")]
    assert starts == ["bench", "fit", "optimise", "export", "validate", "report"]


def test_stages_hand_objects_to_each_other(small_run, tmp_path):
    """The pipeline functions used one by one, as the lead's code does, on a RunDir."""
    camp = pipeline.load_campaign(small_run.campaign)
    src = RunDir.at(small_run.directory)
    rd = RunDir.of(
        store=src.store, models=tmp_path / "models", result=tmp_path / "result", root=tmp_path
    )
    fit = pipeline.fit(camp, rd, kfold=False)
    assert fit.campaign is camp and (tmp_path / "models" / "manifest.json").is_file()
    opt = pipeline.optimise(camp, rd, fitted=fit.fitted, pareto=False)
    assert opt.doc == rd.read_result()
    assert opt.doc["campaign_hash"] == camp.source_hash
    exported = pipeline.export(camp, rd, formats=["dcm"])
    assert [e.path for e in exported] == [tmp_path / "calibration.dcm"]
    assert exported[0].provenance["campaign"] == camp.campaign.name
