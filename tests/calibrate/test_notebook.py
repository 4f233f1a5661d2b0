"""The model-inspection notebook executes end to end on the small campaign's output.

The notebook is run with nbclient on the ``python3`` kernel (the running interpreter's
ipykernel), pointed at the session's ``small_run`` directory through ``CALIBRATE_STORE`` and
``CALIBRATE_RESULT``; the executed copy is inspected for errors and for what an engineer is
meant to see (the quality table with every response, the figures of every section).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

from calibrate.campaign import load_file as load_campaign

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

NOTEBOOK = Path(__file__).resolve().parents[2] / "notebooks" / "model_inspection.ipynb"
ENV = ("CALIBRATE_STORE", "CALIBRATE_RESULT", "CALIBRATE_VALIDATION")


def _execute(nb: nbformat.NotebookNode, cwd: Path, env: dict[str, str]) -> nbformat.NotebookNode:
    """Execute ``nb`` in ``cwd`` with exactly the ``CALIBRATE_*`` variables of ``env``."""
    with pytest.MonkeyPatch.context() as mp:
        for name in ENV:
            mp.delenv(name, raising=False)
        for name, value in env.items():
            mp.setenv(name, value)
        NotebookClient(
            nb,
            kernel_name="python3",
            timeout=300,
            allow_errors=True,
            resources={"metadata": {"path": str(cwd)}},
        ).execute()
    return nb


def _cells(nb: nbformat.NotebookNode, tag: str) -> list[nbformat.NotebookNode]:
    return [c for c in nb.cells if tag in c.get("metadata", {}).get("tags", [])]


def _errors(nb: nbformat.NotebookNode) -> list[str]:
    return [
        f"{o.ename}: {o.evalue}"
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.outputs
        if o.output_type == "error"
    ]


def _html(cell: nbformat.NotebookNode) -> str:
    return "\n".join(
        o["data"]["text/html"] for o in cell.outputs if "data" in o and "text/html" in o["data"]
    )


def _text(cell: nbformat.NotebookNode) -> str:
    parts = []
    for o in cell.outputs:
        if o.output_type == "stream":
            parts.append(o.text)
        elif "data" in o:
            parts.append(o["data"].get("text/plain", "") + o["data"].get("text/markdown", ""))
    return "\n".join(parts)


def _images(cell: nbformat.NotebookNode) -> int:
    return sum(1 for o in cell.outputs if "data" in o and "image/png" in o["data"])


def _upto(nb: nbformat.NotebookNode, tag: str) -> nbformat.NotebookNode:
    """A copy of ``nb`` with its cells up to and including the one tagged ``tag``."""
    cells = nb.cells
    last = next(i for i, c in enumerate(cells) if tag in c.get("metadata", {}).get("tags", []))
    out = nbformat.from_dict(json.loads(json.dumps(nb)))
    out.cells = out.cells[: last + 1]
    return out


@pytest.fixture(scope="module")
def executed(small_run, tmp_path_factory):
    """The notebook executed on the small run (in a scratch working directory)."""
    nb = nbformat.read(NOTEBOOK, as_version=4)
    cwd = tmp_path_factory.mktemp("notebook")
    return _execute(
        nb,
        cwd,
        {
            "CALIBRATE_STORE": str(small_run.directory / "store.db"),
            "CALIBRATE_RESULT": str(small_run.directory / "result"),
        },
    )


def test_committed_notebook_is_valid_and_has_no_outputs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    assert nb.metadata["kernelspec"]["name"] == "python3"
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.outputs == [] and c.execution_count is None for c in code)
    assert sum(c.cell_type == "markdown" for c in nb.cells) >= 8  # explained, not just code
    for tag in (
        "paths",
        "load",
        "quality-table",
        "fit-plots",
        "slices",
        "pareto",
        "maps",
        "validation",
    ):
        assert len(_cells(nb, tag)) == 1, tag


def test_notebook_executes_without_errors(executed):
    assert _errors(executed) == []
    code = [c for c in executed.cells if c.cell_type == "code"]
    assert all(c.execution_count is not None for c in code)


def test_quality_table_shows_every_response(executed, small_run):
    camp = load_campaign(small_run.campaign)
    html = _html(_cells(executed, "quality-table")[0])
    for resp in camp.responses.signals:
        assert f"<td>{resp}</td>" in html, resp
    for col in ("r2", "loo_rmse", "noise_sd", "loo_over_noise", "loo_pct_range", "outliers"):
        assert f"<th>{col}</th>" in html, col
    # the candidate scores table lists the candidate model types
    assert re.search(r"<th>(gp|poly|rbf)</th>", html)


def test_every_section_shows_its_figures(executed, small_run):
    camp = load_campaign(small_run.campaign)
    result = json.loads((small_run.directory / "result" / "result.json").read_text())
    n_ops = len(result["points"])
    assert _images(_cells(executed, "campaign")[0]) == 1
    assert _images(_cells(executed, "fit-plots")[0]) == len(camp.responses.signals)
    assert _images(_cells(executed, "slices")[0]) == n_ops
    assert _images(_cells(executed, "pareto")[0]) == 1
    # per optimised map: baseline / optimised / difference heatmaps, then heatmap + surface
    assert _images(_cells(executed, "maps")[0]) == 2 * len(camp.maps.labels)
    assert _images(_cells(executed, "validation")[0]) == 1


def test_maps_are_compared_with_the_baseline(executed, small_run):
    camp = load_campaign(small_run.campaign)
    cell = _cells(executed, "maps")[0]
    text, html = _text(cell), _html(cell)
    for label in camp.maps.labels.values():
        assert f"**{label}** at the operating points" in text, label
    assert "<th>baseline</th>" in html and "<th>change</th>" in html
    assert "Clamped map cells" in text


def test_validation_comparison_is_shown(executed):
    cell = _cells(executed, "validation")[0]
    html = _html(cell)
    assert "<th>new</th>" in html and "<th>baseline</th>" in html
    assert "fuel [L/100 km]" in html and "change %" in html
    assert "**nedc**" in _text(cell)


def test_slices_report_the_constraint_margins(executed, small_run):
    camp = load_campaign(small_run.campaign)
    html = _html(_cells(executed, "slices")[0])
    for resp in camp.optimisation.constraints:
        assert f"{resp} margin/LOO" in html, resp


def test_paths_relative_default_and_missing(small_run, tmp_path, tmp_path_factory):
    """Relative ``CALIBRATE_*`` paths are found from ``notebooks/`` (Jupyter's working
    directory) as from the repository root; without the variables the notebook opens
    ``demo/run/`` (as ``calibrate demo`` writes it); with neither it says what to do.
    One kernel: the paths cell is re-run in the other situations."""
    nb = nbformat.read(NOTEBOOK, as_version=4)
    for name, target in (("runs/x", small_run.directory), ("demo/run", small_run.directory)):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).symlink_to(target, target_is_directory=True)
    (tmp_path / "notebooks").mkdir()
    empty = tmp_path_factory.mktemp("no_demo_here")
    sub = _upto(nb, "paths")
    paths_src = _cells(sub, "paths")[0].source
    sub.cells.append(
        nbformat.v4.new_code_cell(
            "for _v in ('CALIBRATE_STORE', 'CALIBRATE_RESULT'):\n"
            "    os.environ.pop(_v)\n" + paths_src,
            metadata={"tags": ["default"]},
        )
    )
    sub.cells.append(
        nbformat.v4.new_code_cell(
            f"os.chdir({str(empty)!r})\n" + paths_src, metadata={"tags": ["missing"]}
        )
    )
    done = _execute(
        sub,
        tmp_path / "notebooks",
        {"CALIBRATE_STORE": "runs/x/store.db", "CALIBRATE_RESULT": "runs/x/result"},
    )
    text = _text(_cells(done, "paths")[0])
    assert str(tmp_path / "runs" / "x" / "store.db") in text
    assert str(tmp_path / "runs" / "x" / "validation") in text
    text = _text(_cells(done, "default")[0])
    assert str(tmp_path / "demo" / "run" / "store.db") in text
    errors = _errors(done)
    assert len(errors) == 1 and errors[0].startswith("ConfigError")
    assert "calibrate demo" in errors[0] and "CALIBRATE_STORE" in errors[0]
    assert _cells(done, "missing")[0].outputs[0].output_type == "error"
