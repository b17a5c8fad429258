"""bench/gpu_check.py (issue #34) on the CPU with the tiny presets: every section runs end to end,
so the device's time goes to measuring. Nothing here needs CUDA: the CUDA parts report "no CUDA"."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import gpu_check  # noqa: E402

# What the device image lacks and the script must not need (simulation, video, dask).
BLOCKED = ["mujoco", "av", "dask", "distributed", "gym_aloha", "mink", "imageio", "cv2"]


def _blocker(folder: Path) -> Path:
    for name in BLOCKED:
        (folder / name).mkdir(parents=True)
        (folder / name / "__init__.py").write_text(f"raise ImportError('not on the device: {name}')\n")
    return folder


def test_the_check_runs_end_to_end_on_cpu_without_sim_or_video(tmp_path):
    out, work = tmp_path / "out", tmp_path / "work"
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(_blocker(tmp_path / "blocked")), str(ROOT)]),
        "OMP_NUM_THREADS": "1",
        "PYTHONUNBUFFERED": "1",
    }
    cmd = [sys.executable, str(ROOT / "bench/gpu_check.py"), "--out", str(out), "--work", str(work)]
    cmd += ["--device", "cpu", "--quick", "--plans", "3"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads((out / "gpu_check.json").read_text())
    sections = result["sections"]
    assert list(sections) == list(gpu_check.SECTIONS)
    for name, sec in sections.items():  # each section ran; on the CPU it says so
        assert sec["status"] == "ok (no CUDA: cpu)", (name, sec["status"], sec.get("traceback"))
    assert result["scale"] == "tiny" and result["device"]["bf16_peak_tflops"] is None

    enc = sections["encoders"]["rows"]
    assert [(r["encoder"], r["batch"]) for r in enc] == [
        (n, b) for n in ("vjepa2-tiny", "dinov2-tiny", "vlm-tiny") for b in (1, 2)
    ]
    assert all(r["windows_per_s"] > 0 and r["peak_gib"] is None for r in enc)
    assert enc[0]["out"] == [1, 192, 64]  # 3 views x 4 tubelets x 4 x 4 patches, width 64

    train = sections["train"]["rows"]
    assert [r["run"] for r in train] == ["none, bf16 cache", "pvi, bf16 cache", "pvi, int8 cache"]
    for r in train:
        assert r["samples_per_s"] > 0 and 0 <= r["data_wait_share"] < 1 and r["steps_timed"] == 3
        assert r["flop_model_tflop_per_sample"] > 0 and r["mfu"] is None  # no bf16 peak on a CPU
    assert sections["train"]["cache_gib"]["int8"] < sections["train"]["cache_gib"]["bf16"]

    online = sections["online"]
    assert online["online_ms_per_step"] > 0 and online["speedup"] > 0 and online["predicted_speedup"] > 1

    serve = sections["serve"]
    assert serve["in_process"]["n"] == 3 and serve["serve"]["n"] == 3
    assert serve["serve"]["p99_ms"] >= serve["serve"]["p50_ms"] > 0
    assert set(serve["serve_split"]) == {"encoders_s", "vlm_s", "action_head_s"}

    corr = sections["correctness"]
    assert corr["ok"] and corr["note"].startswith("no CUDA")
    assert {r["what"] for r in corr["forward"]} >= {"vjepa2-tiny", "dinov2-tiny", "vlm-tiny", "pvi tiny loss"}
    assert corr["resume"] == {
        "steps": 20, "stopped_at": 10, "resumed_to": 20, "equal": True,
        "max_abs_weight_diff": 0.0, "losses_equal": True,
    }  # fmt: skip

    md = (out / "gpu_check.md").read_text()
    for header in ("| encoder | batch | windows/s", "| training step | batch | samples/s", "| one plan |"):
        assert header in md
    assert "Cache speed-up" in md and "Kill/resume" in md
    assert time.perf_counter() - t0 < 150


def test_a_spent_budget_skips_every_section_and_still_writes_the_report(tmp_path):
    result = gpu_check.main(["--out", str(tmp_path / "o"), "--work", str(tmp_path / "w"), "--device", "cpu",
                             "--budget-s", "0"])  # fmt: skip
    assert all(s["status"].startswith("timeout:") for s in result["sections"].values())
    assert (tmp_path / "o/gpu_check.md").read_text().startswith("Device: **CPU")


def test_a_section_timeout_interrupts_it():
    with pytest.raises(gpu_check.SectionTimeout):
        with gpu_check.alarm(0.2):
            time.sleep(5)


def test_flop_predictions_are_the_documented_ones():
    from pvi_pipeline.models import ActionHeadConfig

    p = gpu_check.flop_predictions(gpu_check.PAPER)
    assert p["pvi_step"] == pytest.approx(2.92, abs=0.005)  # docs/benchmarks.md, issue #5
    assert p["vjepa2"] == pytest.approx(17.57, abs=0.005)
    assert p["online_over_cached"] == pytest.approx(7.64, abs=0.005)
    none = gpu_check.none_step_flops(ActionHeadConfig.preset("groot-n1.5", backbone_embedding_dim=2048), 896)
    assert 0 < sum(none.values()) < p["pvi_step"] * 1e12  # no aux branch over 6912 tokens


def test_random_checkpoints_load_with_the_real_loaders(tmp_path):
    """The writer the device uses for the paper presets, here on small configs of the same classes."""
    from pvi_pipeline.encoders import load_encoder, load_vlm
    from pvi_pipeline.encoders.presets import DINOV2_TINY, VJEPA2_TINY
    from pvi_pipeline.encoders.vlm import VLM_TINY, build_word_tokenizer

    vlm_cfg = json.loads(json.dumps(VLM_TINY))
    vlm_cfg["language"]["vocab_size"] = len(build_word_tokenizer(vlm_cfg["num_views"])) + 7
    configs = {"v": VJEPA2_TINY, "d": DINOV2_TINY, "vlm": vlm_cfg}
    times = gpu_check.write_random_checkpoints(tmp_path, list(configs), torch.device("cpu"), configs)
    assert set(times) == set(configs)
    frames = torch.zeros(1, 3, 8, 48, 64, 3, dtype=torch.uint8)
    assert load_encoder(str(tmp_path / "v")).encode(frames).shape == (1, 192, 64)
    assert load_encoder(str(tmp_path / "d")).encode(frames).shape == (1, 48, 64)
    emb, mask = load_vlm(str(tmp_path / "vlm")).encode(frames[:, :, -1], ["pick up the cube"])
    assert emb.shape == (1, 96, 64) and mask.any()
