"""Presets and specs: token counts from configs alone, tiny presets on disk, identity, errors."""

import json
import shutil
import threading
import time

import pytest
import torch

from pvi_pipeline.encoders import EncoderSpec, list_presets, load_encoder, spec_from_preset
from pvi_pipeline.encoders.presets import materialize, tiny_preset_dir
from pvi_pipeline.errors import UserError


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    return tmp_path_factory.mktemp("pvi_home")


@pytest.fixture(scope="module")
def frames():
    g = torch.Generator().manual_seed(0)
    return torch.randint(0, 256, (2, 3, 8, 48, 64, 3), generator=g, dtype=torch.uint8)


def vit_params(width, layers, mlp, patch_in, extra):
    """Parameter count of a pre-LN ViT built from Linear layers with biases."""
    linear = lambda i, o: i * o + o  # noqa: E731
    per_layer = 4 * linear(width, width) + 2 * 2 * width + mlp(width)
    return patch_in * width + width + layers * per_layer + 2 * width + extra


def test_list_presets():
    names = list_presets()
    for name in ("vjepa2-tiny", "dinov2-tiny", "vlm-tiny", "vjepa2-vitg-384", "dinov2-giant"):
        assert name in names


def test_vjepa2_vitg_384_sizes_from_config_alone():
    spec = spec_from_preset("vjepa2-vitg-384")
    assert spec.identity == "" and spec.checkpoint == ""
    assert (spec.preprocessing.short_side, spec.preprocessing.crop) == (438, 384)
    assert spec.width == 1408 and spec.frames == "window"
    assert spec.tokens_per_view(8) == 288 * 8 == 2304
    assert spec.tokens(8, 3) == 6912
    assert spec.out_dtype == "bfloat16"
    assert spec.bytes_per_sample(8, 3) == 3 * 2304 * 1408 * 2  # 19.5 MB
    mlp = lambda w: w * 6144 + 6144 + 6144 * w + w  # noqa: E731
    assert spec.num_params == vit_params(1408, 40, mlp, 3 * 2 * 16 * 16, extra=0)  # 1.012 B


def test_vjepa2_shrink_options_in_spec():
    assert spec_from_preset("vjepa2-vitg-384", pool=2).tokens_per_view(8) == 4 * 12 * 12
    assert spec_from_preset("vjepa2-vitg-384", last_tubelet_only=True).tokens_per_view(8) == 576
    both = spec_from_preset("vjepa2-vitg-384", pool=2, last_tubelet_only=True)
    assert both.tokens(8, 3) == 3 * 144
    assert spec_from_preset("vjepa2-vitg-384").tokens_per_view(1) == 576  # one tubelet minimum


def test_dinov2_giant_sizes_from_config_alone():
    spec = spec_from_preset("dinov2-giant")
    assert spec.frames == "last" and spec.width == 1536
    assert spec.tokens_per_view(8) == spec.tokens_per_view(1) == 27 * 27
    assert spec.tokens(8, 3) == 3 * 729
    swiglu = lambda w: 2 * (w * 4096 + 4096) + 4096 * w + w + 2 * w  # noqa: E731  (+ 2 layer scales)
    extra = 2 * 1536 + (1 + 37 * 37) * 1536  # CLS + mask token + position embeddings
    assert spec.num_params == vit_params(1536, 40, swiglu, 3 * 14 * 14, extra)  # 1.136 B
    assert spec_from_preset("dinov2-giant", pool=3).tokens_per_view(8) == 81


def test_option_errors():
    with pytest.raises(UserError, match="last_tubelet_only"):
        spec_from_preset("dinov2-giant", last_tubelet_only=True)
    with pytest.raises(UserError, match="pool"):
        spec_from_preset("vjepa2-tiny", pool=0)


def test_spec_round_trips_through_json(home):
    spec = load_encoder("vjepa2-tiny", home=home, pool=2).spec
    back = EncoderSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert back == spec and back.identity == spec.identity


@pytest.mark.parametrize("name", ["vjepa2-tiny", "dinov2-tiny", "dinov2-reg-tiny"])
def test_tiny_spec_from_config_matches_loaded_model(name, home, frames):
    enc = load_encoder(name, home=home)
    spec = spec_from_preset(name)
    assert (spec.width, spec.num_params, spec.preprocessing) == (
        enc.width,
        enc.spec.num_params,
        enc.spec.preprocessing,
    )
    for t in (8, 3, 1):
        out = enc.encode(frames[:, :, :t])
        assert out.shape == (2, spec.tokens(t, 3), spec.width)


@pytest.mark.parametrize("name", ["vjepa2-tiny", "dinov2-tiny"])
def test_tiny_preset_is_reproducible_on_disk(name, tmp_path, frames):
    a = load_encoder(name, home=tmp_path / "a")
    b = load_encoder(name, home=tmp_path / "b")  # written again from the seed
    folder = tiny_preset_dir(name, tmp_path / "a")
    assert (folder / "config.json").is_file() and list(folder.glob("*.safetensors"))
    assert a.spec.identity == b.spec.identity and len(a.spec.identity) == 64
    out_a, out_b = a.encode(frames), b.encode(frames)
    assert torch.equal(out_a, out_b)
    assert torch.equal(out_a, a.encode(frames))  # deterministic across calls
    # The folder itself is accepted as the name and gives the same identity and outputs.
    c = load_encoder(str(folder))
    assert c.spec.identity == a.spec.identity and c.spec.preset == ""
    assert torch.equal(c.encode(frames), out_a)


def test_changing_a_weight_changes_identity(home, tmp_path, frames):
    from transformers import VJEPA2Model

    folder = tiny_preset_dir("vjepa2-tiny", home)
    model = VJEPA2Model.from_pretrained(folder)
    with torch.no_grad():
        model.encoder.layer[0].mlp.fc1.weight[0, 0] += 1.0
    model.save_pretrained(tmp_path / "edited")
    base, edited = load_encoder(str(folder)), load_encoder(str(tmp_path / "edited"))
    assert base.spec.identity != edited.spec.identity
    assert not torch.equal(base.encode(frames), edited.encode(frames))


def test_preprocessing_and_options_enter_identity(home):
    plain = load_encoder("vjepa2-tiny", home=home).spec.identity
    assert load_encoder("vjepa2-tiny", home=home, pool=2).spec.identity != plain
    assert load_encoder("vjepa2-tiny", home=home, last_tubelet_only=True).spec.identity != plain


def test_materialize_race_leaves_one_complete_folder(tmp_path):
    def write(folder):
        time.sleep(0.05)
        (folder / "who").write_text(threading.current_thread().name)

    results = []
    threads = [
        threading.Thread(target=lambda: results.append(materialize("x", "h", write, tmp_path)), name=f"t{i}")
        for i in range(4)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    final = tmp_path / "presets" / "x" / "h"
    assert results == [final] * 4
    assert (final / "who").read_text() in {t.name for t in threads}
    assert [p.name for p in final.parent.iterdir()] == ["h"]  # no temporary folders left


def test_missing_checkpoint_says_where_to_put_it(tmp_path, monkeypatch):
    monkeypatch.delenv("PVI_CHECKPOINT_DIR", raising=False)
    with pytest.raises(UserError, match="facebook/vjepa2-vitg-fpc64-384.*PVI_CHECKPOINT_DIR"):
        load_encoder("vjepa2-vitg-384")
    with pytest.raises(UserError, match=str(tmp_path / "nope")):
        load_encoder("dinov2-giant", checkpoint=tmp_path / "nope")
    monkeypatch.setenv("PVI_CHECKPOINT_DIR", str(tmp_path))
    with pytest.raises(UserError, match="vjepa2-vitg-fpc64-384"):
        load_encoder("vjepa2-vitg-384")


def test_checkpoint_dir_env_is_used_and_geometry_checked(home, tmp_path, monkeypatch):
    # A folder found through $PVI_CHECKPOINT_DIR/<HF repo name> is read, and its config must be ViT-g.
    shutil.copytree(tiny_preset_dir("vjepa2-tiny", home), tmp_path / "vjepa2-vitg-fpc64-384")
    monkeypatch.setenv("PVI_CHECKPOINT_DIR", str(tmp_path))
    with pytest.raises(UserError, match="hidden_size.*64.*1408"):
        load_encoder("vjepa2-vitg-384")


def test_unknown_names_and_folders(tmp_path):
    with pytest.raises(UserError, match="vjepa2-tiny"):
        load_encoder("no-such-encoder")
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "bert"}))
    with pytest.raises(UserError, match="bert"):
        load_encoder(str(tmp_path))
    with pytest.raises(UserError, match="load_vlm"):
        load_encoder("vlm-tiny")
