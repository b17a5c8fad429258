"""Parameter breakdown against the paper's supplementary tables (meta device, real configs)."""

from __future__ import annotations

import pytest
import typer
from typer.testing import CliRunner

from pvi_pipeline.models.params import PAPER_TABLES, ROWS, param_breakdown
from pvi_pipeline.stages import params as params_stage

AUX = {"vjepa2": "vjepa2-vitg-384", "dinov2": "dinov2-giant", "both": "both"}
# every (method, encoder) table of the paper except ControlVLA (see models/params.py docstring)
MATCHED = [key for key in PAPER_TABLES if key[0] != "controlvla"]


def test_frozen_module_counts_from_transformers_configs():
    # docs/reference/groot_n15_action_head.md §3.1, lm_head counted separately
    assert params_stage.vlm_params() == 1_655_357_376
    assert params_stage.encoder_params("vjepa2-vitg-384")[1] == 1408
    assert params_stage.encoder_params("dinov2-giant")[1] == 1536


@pytest.mark.parametrize(("method", "aux"), MATCHED)
def test_breakdown_matches_paper_table(method, aux):
    bd = params_stage.breakdown("groot-n1.5", method, AUX[aux])
    paper = PAPER_TABLES[(method, aux)]
    for row in ROWS:
        got = bd["rows"][row]
        assert (round(got["trainable"] / 1e9, 3), round(got["total"] / 1e9, 3)) == paper[row], row
    assert (round(bd["total"]["trainable"] / 1e9, 3), round(bd["total"]["total"] / 1e9, 3)) == paper[
        "Total model"
    ]
    assert round(100 * bd["trainable_ratio"], 2) == paper["ratio"]


def test_pvi_vjepa2_exact_counts():
    bd = params_stage.breakdown("groot-n1.5", "pvi", "vjepa2-vitg-384")
    # DiT copy + 16 Linear(1536->1536) + Linear(1408->2048); the copy's unused output head is frozen
    assert bd["rows"]["Plug-in branch"] == {"trainable": 584_750_080, "total": 591_045_632}
    assert bd["rows"]["Others"] == {"trainable": 316_982_272, "total": 518_419_456}
    assert bd["total"]["trainable"] == 901_732_352  # the paper's 901.73 M


def test_controlvla_count_is_projector_plus_zero_kv():
    bd = param_breakdown("groot-n1.5", method="controlvla", aux_dims={"vjepa2": 1408})
    assert bd["rows"]["Plug-in branch"]["total"] == (1408 * 2048 + 2048) + 8 * 2 * (2048 * 1536 + 1536)


def test_params_command_prints_the_table():
    app = typer.Typer()
    app.command("params")(params_stage.command)
    app.command("other")(lambda: None)
    result = CliRunner().invoke(app, ["params", "--method", "pvi", "--aux", "vjepa2-vitg-384"])
    assert result.exit_code == 0, result.output
    lines = {line.split("  ")[0]: line for line in result.output.splitlines()}
    assert "0.585 | 0.591" in lines["Plug-in branch"] and "0.902 | 4.327" in lines["Total model"]
    assert "20.84%" in lines["Trainable ratio"]
    bad = CliRunner().invoke(app, ["params", "--aux", "clip"])
    assert bad.exit_code != 0


def test_tiny_preset_prints_millions_instead_of_zero_billions():
    app = typer.Typer()
    app.command("params")(params_stage.command)
    app.command("other")(lambda: None)
    result = CliRunner().invoke(app, ["params", "--preset", "tiny"])
    assert result.exit_code == 0, result.output
    lines = {line.split("  ")[0]: line for line in result.output.splitlines()}
    assert "(M params)" in result.output
    bd = params_stage.breakdown("tiny", "pvi", "vjepa2-vitg-384")
    dit = bd["rows"]["Main DiT"]["total"]
    assert dit > 0 and f"{dit / 1e6:.3f}" in lines["Main DiT"]
    assert "(B params)" in CliRunner().invoke(app, ["params"]).output
