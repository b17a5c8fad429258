"""N1.5 action-head checkpoints load strictly by name; base identity."""

from __future__ import annotations

import json

import pytest
import torch
from models_helpers import TINY_KEY_DIMS, documented_n15_keys, tiny_head
from safetensors.torch import save_file

from pvi_pipeline.errors import UserError
from pvi_pipeline.models import ActionHeadConfig, base_identity, load_groot_action_head


def test_full_size_n15_keys_load_strictly_on_meta():
    shapes = documented_n15_keys()
    assert len(shapes) == 314
    sd = {k: torch.empty(s, device="meta") for k, s in shapes.items()}
    sd["backbone.eagle_model.mlp1.0.weight"] = torch.empty(2048, 1152, device="meta")  # ignored
    head = load_groot_action_head(sd, device="meta")
    assert sum(p.numel() for p in head.parameters()) == 1_068_806_144
    assert {("action_head." + k) for k in head.state_dict()} == set(shapes)


def _tiny_sd(prefix: str = "action_head.") -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {
        prefix + k[len("action_head.") :]: torch.randn(s, generator=g)
        for k, s in documented_n15_keys(**TINY_KEY_DIMS).items()
    }


def test_reduced_size_real_tensors_load_and_are_used():
    sd = _tiny_sd()
    head = load_groot_action_head(sd, ActionHeadConfig.preset("tiny"))
    loaded = head.state_dict()
    for key, value in sd.items():
        assert torch.equal(loaded[key[len("action_head.") :]], value), key
    # LeRobot ports prefix the keys with `_groot_model.`
    port = load_groot_action_head(_tiny_sd("_groot_model.action_head."), ActionHeadConfig.preset("tiny"))
    assert torch.equal(port.future_tokens.weight, head.future_tokens.weight)


def test_mismatches_name_the_keys():
    sd = _tiny_sd()
    del sd["action_head.future_tokens.weight"]
    with pytest.raises(UserError, match="future_tokens.weight"):
        load_groot_action_head(sd, ActionHeadConfig.preset("tiny"))
    sd = _tiny_sd()
    sd["action_head.vlln.weight"] = torch.zeros(65)
    with pytest.raises(UserError, match=r"vlln.weight: checkpoint \(65,\)"):
        load_groot_action_head(sd, ActionHeadConfig.preset("tiny"))


def test_hf_folder_with_config_json(tmp_path):
    sd = _tiny_sd()
    save_file(sd, str(tmp_path / "model.safetensors"))
    # A GR00T config.json describes N1.5 defaults (dropout 0.2, 0.02 init) at the tiny widths.
    tiny = ActionHeadConfig.preset("tiny", dropout=0.2, vl_dropout=0.2, embodiment_init_std=0.02)
    config = {
        "action_head_cfg": {
            "hidden_size": 64,
            "input_embedding_dim": 64,
            "backbone_embedding_dim": 64,
            "num_target_vision_tokens": 4,
            "max_seq_len": 64,
            "diffusion_model_cfg": {
                "num_layers": 4,
                "num_attention_heads": 4,
                "attention_head_dim": 16,
                "dropout": 0.2,
            },
            "vl_self_attention_cfg": {"num_layers": 1, "num_attention_heads": 4, "attention_head_dim": 16},
        }
    }
    (tmp_path / "config.json").write_text(json.dumps(config))
    head = load_groot_action_head(tmp_path)
    assert head.cfg == tiny
    assert torch.equal(head.vlln.bias, sd["action_head.vlln.bias"])
    with pytest.raises(UserError, match="not found"):
        load_groot_action_head(tmp_path / "missing")


def test_base_identity_tracks_weights():
    a, b = tiny_head(seed=0), tiny_head(seed=0)
    assert base_identity(a) == base_identity(b)
    with torch.no_grad():
        b.model.proj_out_2.bias[0] += 1e-3
    assert base_identity(a) != base_identity(b)
