"""Tests for lgssm_ppl.report: sections and figures of a run end up in report.md."""
from __future__ import annotations

import json

import numpy as np
import pytest

from lgssm_ppl import plots, report
from lgssm_ppl.cli import main


def _make_run(tmp_path):
    run = tmp_path / "run-1"
    s = np.arange(1, 6)
    plots.plot_mse_curves(s, {"with α": (s, s - 0.5, s + 0.5)}, run / "figures" / "mse.png")
    plots.plot_alpha_histograms({"clean": np.ones(5), "noise": np.full(5, 0.1)},
                                run / "figures" / "unclaimed.png")
    (run / "episodes").mkdir()
    (run / "episodes" / "a.mcap").write_bytes(b"")
    report.write_section(run, "prediction", "Prediction", order=10, text="Some *text*.",
                         tables=[{"caption": "MSE", "columns": ["model", "mse", "n"],
                                  "rows": [["with α", 0.0123456, 3], ["without | α", float("nan"), 4]]}],
                         figures=[{"path": "figures/mse.png", "caption": "per-step MSE"},
                                  {"path": "figures/gone.png", "caption": "missing"}],
                         data={"mse": np.array([1.0, 2.0])})
    report.write_section(run, "first", "First section", order=1)
    return run


def test_report_renders_sections_in_order_with_every_figure(tmp_path):
    run = _make_run(tmp_path)
    text = report.write_report(run).read_text()
    assert text.index("## First section") < text.index("## Prediction")
    assert "| with α | 0.01235 | 3 |" in text
    assert "without \\| α" in text and "nan" in text
    assert "![per-step MSE](figures/mse.png)" in text
    assert "(figure `figures/gone.png` is missing)" in text
    # a figure no section claimed is still shown, once
    assert text.count("](figures/unclaimed.png)") == 1 and "## Other figures" in text
    assert "`episodes/`: 1 MCAP episode log" in text
    data = json.loads((run / "results" / "prediction.json").read_text())["data"]
    assert data == {"mse": [1.0, 2.0]}


def test_report_cli(tmp_path, capsys):
    run = _make_run(tmp_path)
    assert main(["report", str(run)]) == 0
    assert str(run / "report.md") in capsys.readouterr().out
    assert main(["report", str(tmp_path / "nope")]) == 2
    assert "no run folder" in capsys.readouterr().err


def test_report_rejects_bad_inputs(tmp_path):
    with pytest.raises(ValueError, match="nothing|no results"):
        report.write_report(tmp_path)
    with pytest.raises(ValueError, match="has 1 cells for 2 columns"):
        report.write_section(tmp_path, "x", "X", tables=[{"columns": ["a", "b"], "rows": [[1]]}])
    with pytest.raises(ValueError, match="relative"):
        report.write_section(tmp_path, "x", "X", figures=[{"path": "/abs.png"}])
    with pytest.raises(ValueError, match="section name"):
        report.write_section(tmp_path, "../x", "X")
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad.json is not valid JSON"):
        report.write_report(tmp_path)
