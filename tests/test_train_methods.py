"""Every injection method trains through the real trainer on the real cache: exactly its trainable
set moves and every frozen tensor stays byte-identical; and fine-tuning from N1.5 action-head
weights (`--init` a reduced-size, real-format safetensors with a GR00T config.json)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

from pvi_pipeline.errors import UserError
from pvi_pipeline.models import list_methods
from pvi_pipeline.schemas.run import TrainConfig
from pvi_pipeline.training import distributed
from pvi_pipeline.training.checkpoint import last_checkpoint
from pvi_pipeline.training.loop import train_loop
from pvi_pipeline.training.run import load_run
from pvi_pipeline.training.session import build_policy, make_loader, prepare, train

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import finetune_cfg, shared_base_run, shared_cache  # noqa: E402


@pytest.fixture(scope="session")
def demo_cache(tmp_path_factory) -> Path:
    return shared_cache(tmp_path_factory)


@pytest.fixture(scope="session")
def base_run(tmp_path_factory) -> Path:
    return shared_base_run(tmp_path_factory)


def _cfg(cache, out, **kw) -> TrainConfig:
    return finetune_cfg(cache, out, **kw)


def _bytes(t: torch.Tensor) -> bytes:
    return t.detach().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()


@pytest.mark.parametrize("method", list_methods())
def test_only_the_methods_trainable_parameters_change(method, demo_cache, base_run, tmp_path):
    cfg = _cfg(demo_cache, tmp_path / method, method=method, init=str(base_run))
    prepared = prepare(cfg)
    built = build_policy(cfg, prepared, rank=0, device=torch.device("cpu"))
    trainable = {n for n, _ in built.trainable}
    before = {k: _bytes(v) for k, v in built.policy.state_dict().items()}  # parameters and buffers
    loader = make_loader(cfg, prepared.record, distributed.DistInfo())
    try:
        res = train_loop(built.policy, built.trainable, loader, cfg, cfg.out, progress=False)
    finally:
        loader.close()
    assert res.step == 3 and all(torch.isfinite(torch.tensor(res.losses)))
    after = {k: _bytes(v) for k, v in built.policy.state_dict().items()}
    assert after.keys() == before.keys()
    changed = {k for k in before if after[k] != before[k]}

    frozen = set(before) - trainable
    assert not changed & frozen, f"{method}: frozen tensors moved: {sorted(changed & frozen)[:5]}"
    assert trainable, method
    unchanged = sorted(trainable - changed)
    # zero-init layers pass no gradient to what feeds them at step 1, so by step 3 all have moved
    assert not unchanged, f"{method}: trainable tensors that never moved: {unchanged[:5]} ({len(unchanged)})"
    # the trainer really trained the method's own set: the head outside it stays the base's
    base_weights = last_checkpoint(base_run / "checkpoints").load_weights()
    head = built.head.state_dict()
    for name, value in base_weights.items():
        if f"head.{name}" in frozen:
            assert torch.equal(head[name], value), name
    print(f"{method}: {len(trainable)} trainable tensors moved, {len(frozen)} frozen unchanged")


# ---- N1.5 action-head weights as the base ------------------------------------------------------


def _n15_config(dims: dict) -> dict:
    """A GR00T N1.5 config.json, reduced to `dims` (models_helpers.TINY_KEY_DIMS naming)."""
    return {
        "architectures": ["GR00T_N1_5"],
        "action_head_cfg": {
            "action_horizon": 16,
            "max_state_dim": 64,
            "max_action_dim": 32,
            "hidden_size": dims["hidden"],
            "input_embedding_dim": dims["inner"],
            "backbone_embedding_dim": dims["vl_dim"],
            "num_target_vision_tokens": dims["future"],
            "max_seq_len": dims["max_seq"],
            "diffusion_model_cfg": {
                "num_layers": dims["layers"],
                "num_attention_heads": 4,
                "attention_head_dim": dims["inner"] // 4,
                "dropout": 0.2,
                "interleave_self_attention": True,
            },
            "vl_self_attention_cfg": {
                "num_layers": dims["vl_layers"],
                "num_attention_heads": 4,
                "attention_head_dim": dims["vl_dim"] // 4,
                "dropout": 0.2,
            },
        },
    }


def write_n15_head(folder: Path, seed: int = 0) -> Path:
    """`folder/model.safetensors` + `folder/config.json` in GR00T N1.5's format, at the tiny sizes.

    Keys and shapes are the documented N1.5 `action_head.*` ones (written out from the reference
    in models_helpers, not read off our module), plus backbone keys the loader must skip.
    """
    from models_helpers import TINY_KEY_DIMS, documented_n15_keys
    from safetensors.torch import save_file

    folder.mkdir(parents=True, exist_ok=True)
    g = torch.Generator().manual_seed(seed)
    tensors = {k: 0.05 * torch.randn(s, generator=g) for k, s in documented_n15_keys(**TINY_KEY_DIMS).items()}
    tensors["backbone.eagle_model.mlp1.0.weight"] = torch.randn(8, 4, generator=g)
    save_file(tensors, str(folder / "model.safetensors"), metadata={"format": "pt"})
    (folder / "config.json").write_text(json.dumps(_n15_config(TINY_KEY_DIMS)))
    return folder / "model.safetensors"


def test_fine_tune_pvi_from_n15_action_head_safetensors(demo_cache, tmp_path):
    weights = write_n15_head(tmp_path / "n15")
    out = tmp_path / "pvi"
    res = train(_cfg(demo_cache, out, steps=2, checkpoint_every=2, init=str(weights)), progress=False)
    assert res.step == 2
    record = json.loads((out / "config.json").read_text())
    assert record["base"]["kind"] == "groot" and record["base"]["path"] == str(weights.resolve())
    assert record["head"]["num_layers"] == 4 and record["head"]["backbone_embedding_dim"] == 64

    run = load_run(out)
    from safetensors.torch import load_file

    saved = last_checkpoint(out / "checkpoints").load_weights()  # the method's trainable set
    params = dict(run.policy.named_parameters())
    assert saved and all(torch.equal(params[k], v) for k, v in saved.items())
    file = load_file(str(weights))
    head = run.policy.head.state_dict()
    frozen_from_file = [k for k in file if k.startswith("action_head.") and "head." + k[12:] not in saved]
    assert any(".transformer_blocks." in k for k in frozen_from_file)  # the main DiT is frozen
    for key in frozen_from_file:  # ... and is the file's, bit for bit
        assert torch.equal(head[key[len("action_head.") :]], file[key]), key
    assert any(k.startswith("injectors") for k in saved)

    # the same weights as a GR00T checkpoint folder (config.json + *.safetensors) work too
    folder_run = train(
        _cfg(demo_cache, tmp_path / "pvi_dir", steps=1, checkpoint_every=1, init=str(weights.parent)),
        progress=False,
    )
    assert folder_run.step == 1


def test_n15_init_errors_name_the_file(demo_cache, tmp_path):
    weights = write_n15_head(tmp_path / "n15")
    lone = tmp_path / "lone" / "head.safetensors"
    lone.parent.mkdir()
    lone.write_bytes(weights.read_bytes())
    # no config.json: read as the full-size N1.5 head, which reads 2048-d embeddings
    with pytest.raises(UserError, match=r"head.safetensors.*2048-d.*64-d"):
        train(_cfg(demo_cache, tmp_path / "a", init=str(lone)), progress=False)
    (lone.parent / "config.json").write_text(json.dumps({"model_type": "bert"}))
    with pytest.raises(UserError, match=r"config.json.*action_head_cfg"):
        train(_cfg(demo_cache, tmp_path / "b", init=str(lone)), progress=False)
    config = _n15_config(
        {"hidden": 64, "inner": 64, "vl_dim": 64, "future": 4, "max_seq": 64, "layers": 6, "vl_layers": 1}
    )
    (lone.parent / "config.json").write_text(json.dumps(config))  # says 6 layers, the file has 4
    with pytest.raises(UserError, match=r"head.safetensors.*transformer_blocks.4"):
        train(_cfg(demo_cache, tmp_path / "c", init=str(lone)), progress=False)
    assert not any((tmp_path / d).exists() for d in "abc")
