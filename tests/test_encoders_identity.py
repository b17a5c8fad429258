"""checkpoint_spec: the full spec (weights identity included) without building the model, always
equal to what load_encoder / load_vlm compute."""

import shutil

import pytest

from pvi_pipeline.encoders import checkpoint_spec, load_encoder, load_vlm, spec_from_preset
from pvi_pipeline.encoders.presets import tiny_preset_dir
from pvi_pipeline.encoders.vlm import resolve_vlm_folder
from pvi_pipeline.errors import UserError


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    return tmp_path_factory.mktemp("pvi_home_identity")


@pytest.mark.parametrize("name", ["vjepa2-tiny", "dinov2-tiny"])
@pytest.mark.parametrize("options", [{}, {"pool": 2}])
def test_checkpoint_spec_equals_loaded_encoder_spec(name, options, home):
    spec = checkpoint_spec(name, home=home, dtype="float32", **options)
    loaded = load_encoder(name, home=home, **options).spec
    assert len(spec.identity) == 64
    assert spec.identity == loaded.identity
    assert spec == loaded  # every field: checkpoint folder, parameter count, preprocessing, ...
    assert spec_from_preset(name, **options).identity == ""  # config alone: weights unknown


def test_checkpoint_spec_equals_loaded_vlm_spec(home):
    spec = checkpoint_spec("vlm-tiny", home=home)
    loaded = load_vlm("vlm-tiny", home=home).spec
    assert len(spec.identity) == 64 and spec == loaded


def test_checkpoint_spec_writes_the_tiny_preset_like_load_encoder(tmp_path):
    spec = checkpoint_spec("vjepa2-tiny", home=tmp_path)
    folder = tiny_preset_dir("vjepa2-tiny", tmp_path)
    assert spec.checkpoint == str(folder.resolve()) and list(folder.glob("*.safetensors"))


def test_a_changed_tensor_changes_the_identity(home, tmp_path):
    from safetensors.torch import load_file, save_file

    folder = tiny_preset_dir("dinov2-tiny", home)
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    same = checkpoint_spec(str(copy))
    assert same.identity == checkpoint_spec("dinov2-tiny", home=home).identity  # where is not what
    weights = copy / "model.safetensors"
    tensors = load_file(weights)
    key = sorted(tensors)[0]
    tensors[key] = tensors[key].clone()
    tensors[key].view(-1)[0] += 1.0
    save_file(tensors, weights, metadata={"format": "pt"})
    edited = checkpoint_spec(str(copy))
    assert edited.identity != same.identity
    assert edited.identity == load_encoder(str(copy)).spec.identity


def test_vlm_folder_with_more_layers_than_select_layer(home, tmp_path):
    from transformers import Qwen3Config, Qwen3Model

    folder, _ = resolve_vlm_folder("vlm-tiny", None, home)
    copy = tmp_path / "vlm3"
    shutil.copytree(folder, copy)
    config = Qwen3Config.from_pretrained(folder / "language_model")
    config.num_hidden_layers, config.layer_types = 3, config.layer_types + config.layer_types[-1:]
    Qwen3Model.from_pretrained(folder / "language_model", config=config).save_pretrained(
        copy / "language_model"
    )
    spec = checkpoint_spec(str(copy), dtype="float32")
    assert spec == load_vlm(str(copy)).spec
    assert spec.identity != checkpoint_spec("vlm-tiny", home=home).identity  # layer 3's bytes differ


def test_paper_preset_without_weights_says_where_to_put_them(monkeypatch, tmp_path):
    monkeypatch.delenv("PVI_CHECKPOINT_DIR", raising=False)
    with pytest.raises(UserError, match="facebook/vjepa2-vitg-fpc64-384"):
        checkpoint_spec("vjepa2-vitg-384")
    with pytest.raises(UserError, match="GR00T-N1.5-3B"):
        checkpoint_spec("vlm-groot-n1.5")
    with pytest.raises(UserError, match="not a preset"):
        checkpoint_spec(str(tmp_path / "missing"))


def test_weights_digest_sees_a_rewritten_file(home, tmp_path):
    """The per-file hash memo is keyed by size and mtime: rewriting a file is noticed."""
    import os

    from pvi_pipeline.encoders.spec import weights_digest

    copy = tmp_path / "w"
    shutil.copytree(tiny_preset_dir("dinov2-tiny", home), copy)
    before = weights_digest(copy)
    path = copy / "model.safetensors"
    data = bytearray(path.read_bytes())
    data[-1] ^= 1
    st = path.stat()
    path.write_bytes(bytes(data))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))  # a new mtime even on coarse clocks
    assert weights_digest(copy) != before
