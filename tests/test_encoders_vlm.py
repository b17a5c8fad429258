"""VLM (GR00T N1.5 Eagle recipe): shapes, mask, prompt, determinism, tokenizer folder, sizes."""

import dataclasses

import pytest
import torch

from pvi_pipeline.encoders import load_vlm, spec_from_preset
from pvi_pipeline.encoders.vlm import IMG_CONTEXT, UNK, VLMEncoder, resolve_vlm_folder
from pvi_pipeline.errors import UserError

B, V = 2, 3
TASKS = ["Pick up the red cube", "Insert the peg into the socket with both arms"]


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    return tmp_path_factory.mktemp("pvi_home")


@pytest.fixture(scope="module")
def vlm(home):
    return load_vlm("vlm-tiny", home=home)


@pytest.fixture(scope="module")
def images():
    g = torch.Generator().manual_seed(2)
    return torch.randint(0, 256, (B, V, 48, 64, 3), generator=g, dtype=torch.uint8)


def test_shape_mask_and_padding(vlm, images):
    emb, mask = vlm.encode(images, TASKS)
    s = vlm.max_tokens
    assert emb.shape == (B, s, vlm.width) == (B, 96, 64) and emb.dtype == torch.float32
    assert mask.shape == (B, s) and mask.dtype == torch.bool
    # Left padding: False...False True...True, and padding rows are zero.
    assert torch.equal(mask, mask.cummax(dim=1).values) and mask[:, -1].all()
    assert (emb[~mask] == 0).all() and torch.isfinite(emb).all()
    n_fixed = (
        3 * (1 + 1 + 16 + 1) + 2 + 3
    )  # per view <image i><img>16 x IMG_CONTEXT</img>; "<|im_start|> user", "<|im_end|> <|im_start|> assistant"
    assert mask.sum(1).tolist() == [n_fixed + 5, n_fixed + 9]


def test_deterministic_and_depends_on_images_and_text(vlm, images):
    emb, mask = vlm.encode(images, TASKS)
    emb2, mask2 = vlm.encode(images, TASKS)
    assert torch.equal(emb, emb2) and torch.equal(mask, mask2)
    other_text, _ = vlm.encode(images, ["Pick up the blue cube", TASKS[1]])
    assert not torch.allclose(other_text[0], emb[0]) and torch.allclose(other_text[1], emb[1], atol=1e-6)
    other_img = images.clone()
    other_img[0, 1] = 255 - other_img[0, 1]
    assert not torch.allclose(vlm.encode(other_img, TASKS)[0][0], emb[0])


def test_image_embeddings_fill_the_img_context_slots(vlm):
    ids, mask = vlm.tokenize(TASKS)
    img_id = vlm.tokenizer.convert_tokens_to_ids(IMG_CONTEXT)
    assert ((ids == img_id).sum(1) == V * vlm.spec.image_tokens_per_view).all()
    unk = vlm.tokenizer.convert_tokens_to_ids(UNK)
    assert (vlm.tokenize(["frobnicate the cube"])[0] == unk).sum() == 1


def test_real_tokens_do_not_depend_on_the_padded_length(vlm, images):
    longer = VLMEncoder(vlm.backbone, vlm.tokenizer, dataclasses.replace(vlm.spec, max_tokens=130))
    emb, mask = vlm.encode(images, TASKS)
    emb_long, mask_long = longer.encode(images, TASKS)
    for b in range(B):
        torch.testing.assert_close(emb_long[b][mask_long[b]], emb[b][mask[b]], rtol=1e-4, atol=1e-5)


def test_long_instruction_is_truncated_with_a_warning(vlm, images):
    with pytest.warns(UserWarning, match="keeping the first"):
        emb, mask = vlm.encode(images, ["pick " * 200, "place"])
    assert mask[0].all() and emb.shape[1] == vlm.max_tokens


def test_reload_is_bitwise_identical(vlm, home, tmp_path, images):
    again = load_vlm("vlm-tiny", home=home)
    fresh = load_vlm("vlm-tiny", home=tmp_path)  # written again from the seed
    assert vlm.spec.identity == again.spec.identity == fresh.spec.identity
    emb = vlm.encode(images, TASKS)[0]
    assert torch.equal(emb, fresh.encode(images, TASKS)[0])


def test_tokenizer_folder_loads_with_transformers(home):
    from transformers import PreTrainedTokenizerFast

    folder, _ = resolve_vlm_folder("vlm-tiny", None, home)
    tok = PreTrainedTokenizerFast.from_pretrained(folder / "tokenizer")
    assert tok.padding_side == "left" and tok.pad_token == "[PAD]"
    assert (
        len(tok(f"<|im_start|>user {IMG_CONTEXT}{IMG_CONTEXT} pick", add_special_tokens=False)["input_ids"])
        == 5
    )


def test_bad_inputs(vlm, images):
    with pytest.raises(UserError, match="views"):
        vlm.encode(images[:, :2], TASKS)
    with pytest.raises(UserError, match="instructions"):
        vlm.encode(images, TASKS[:1])


def test_groot_n15_sizes_from_config_alone():
    spec = spec_from_preset("vlm-groot-n1.5")
    assert (spec.width, spec.image_tokens_per_view, spec.select_layer) == (2048, 256, 12)
    # docs/reference/groot_n15_action_head.md §3.1: unique VLM params, lm_head tied
    assert spec.num_params == 1_344_716_736
    with pytest.raises(UserError, match="GR00T-N1.5-3B"):
        load_vlm("vlm-groot-n1.5")


def test_tiny_spec_from_config_matches_loaded(vlm):
    import json

    from pvi_pipeline.encoders import VLMSpec

    assert VLMSpec.from_dict(json.loads(json.dumps(vlm.spec.to_dict()))) == vlm.spec
    spec = spec_from_preset("vlm-tiny")
    assert (spec.max_tokens, spec.width, spec.num_params) == (vlm.max_tokens, vlm.width, vlm.spec.num_params)


def test_only_the_first_select_layer_layers_are_loaded(vlm, home, tmp_path, images):
    import shutil

    from transformers import Qwen3Config, Qwen3Model

    folder, _ = resolve_vlm_folder("vlm-tiny", None, home)
    copy = tmp_path / "vlm3"
    shutil.copytree(folder, copy)
    # A deeper LLM (3 layers) behind the same select_layer = 2: layer 3 must not change the output.
    config = Qwen3Config.from_pretrained(folder / "language_model")
    config.num_hidden_layers, config.layer_types = 3, config.layer_types + config.layer_types[-1:]
    deeper = Qwen3Model.from_pretrained(folder / "language_model", config=config)
    deeper.save_pretrained(copy / "language_model")
    loaded = load_vlm(str(copy))
    assert len(loaded.backbone.language_model.model.layers) == 2
    assert torch.equal(loaded.encode(images, TASKS)[0], vlm.encode(images, TASKS)[0])


def test_tiny_vocabulary_covers_the_sim_task_instructions(vlm):
    sim = pytest.importorskip("pvi_pipeline.sim")
    if not hasattr(sim, "list_tasks"):
        pytest.skip("pvi_pipeline.sim has no task registry yet")
    unk = vlm.tokenizer.convert_tokens_to_ids(UNK)
    for name in sim.list_tasks():
        instruction = sim.get_task(name).instruction
        assert unk not in vlm.tokenize([instruction])[0], f"{name}: {instruction!r} has unknown words"


def test_groot_checkpoint_backbone_converts_by_key_name(vlm, home, tmp_path, images):
    """An N1.5-layout checkpoint (keys `backbone.eagle_model.*`, lm_head only, extra layers and
    action-head tensors) converts into a folder that reproduces the backbone exactly."""
    from safetensors.torch import save_file

    from pvi_pipeline.encoders.vlm import VLM_TINY, convert_groot_backbone

    folder, _ = resolve_vlm_folder("vlm-tiny", None, home)
    state = {f"backbone.eagle_model.{k}": v.clone() for k, v in vlm.backbone.state_dict().items()}
    embed = state.pop("backbone.eagle_model.language_model.model.embed_tokens.weight")
    state["backbone.eagle_model.language_model.lm_head.weight"] = embed  # tied, stored once (ref §5.3)
    layer = "backbone.eagle_model.language_model.model.layers."
    state.update(
        {
            k.replace(layer + "1.", layer + "7."): v.clone()
            for k, v in state.items()
            if k.startswith(layer + "1.")
        }
    )
    state["action_head.vlln.weight"] = torch.ones(4)
    save_file(state, tmp_path / "model.safetensors")
    config = {**VLM_TINY, "language": {**VLM_TINY["language"], "vocab_size": len(vlm.tokenizer)}}
    out = convert_groot_backbone(tmp_path, folder / "tokenizer", tmp_path / "vlm", config=config)
    converted = load_vlm(str(out))
    assert torch.equal(converted.encode(images, TASKS)[0], vlm.encode(images, TASKS)[0])
    with pytest.raises(UserError, match="not a GR00T"):
        convert_groot_backbone(
            tmp_path / "vlm" / "tokenizer", folder / "tokenizer", tmp_path / "x", config=config
        )
