"""V-JEPA2 and DINOv2 wrappers: shapes, frames used, layout, batching, determinism, frozen."""

import pytest
import torch

from pvi_pipeline.encoders import load_encoder
from pvi_pipeline.encoders.preprocessing import preprocess
from pvi_pipeline.encoders.presets import tiny_preset_dir
from pvi_pipeline.errors import UserError

B, V, T = 2, 3, 8


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    return tmp_path_factory.mktemp("pvi_home")


@pytest.fixture(scope="module")
def frames():
    g = torch.Generator().manual_seed(1)
    return torch.randint(0, 256, (B, V, T, 48, 64, 3), generator=g, dtype=torch.uint8)


@pytest.mark.parametrize(
    "name,n_view", [("vjepa2-tiny", 4 * 16), ("dinov2-tiny", 16), ("dinov2-reg-tiny", 16)]
)
def test_encode_shape_dtype_determinism(name, n_view, home, frames):
    enc = load_encoder(name, home=home)
    out = enc.encode(frames)
    assert out.shape == (B, V * n_view, 64) == (B, enc.tokens(T, V), enc.width)
    assert out.dtype == enc.out_dtype == torch.float32
    assert not out.requires_grad and torch.isfinite(out).all()
    assert torch.equal(out, enc.encode(frames))
    assert torch.equal(enc.encode(frames.numpy()), out)  # numpy input too


@pytest.mark.parametrize("name", ["vjepa2-tiny", "dinov2-tiny"])
def test_frozen_and_one_forward_per_call(name, home, frames):
    enc = load_encoder(name, home=home)
    enc.train()
    assert not enc.training and not enc.model.training
    assert not any(p.requires_grad for p in enc.parameters())
    calls = []
    handle = enc.model.register_forward_hook(lambda m, i, o: calls.append(1))
    enc.encode(frames)
    handle.remove()
    assert len(calls) == 1  # one batched forward over B·V


def test_vjepa2_matches_hf_encoder_on_the_paper_layout(home, frames):
    from transformers import VJEPA2Model

    enc = load_encoder("vjepa2-tiny", home=home)
    hf = VJEPA2Model.from_pretrained(tiny_preset_dir("vjepa2-tiny", home)).eval()
    x = preprocess(frames.reshape(B * V * T, 48, 64, 3), enc.spec.preprocessing)  # [B·V·T, 3, 64, 64]
    paper = x.reshape(B * V, T, 3, 64, 64).permute(0, 2, 1, 3, 4)  # the paper's [B·V, C, T, H, W]
    with torch.no_grad():
        ref = hf.get_vision_features(paper.permute(0, 2, 1, 3, 4))  # HF takes [B·V, T, C, H, W]
    torch.testing.assert_close(enc.encode(frames), ref.reshape(B, -1, 64), rtol=0, atol=1e-6)


def test_vjepa2_uses_the_whole_window(home, frames):
    enc = load_encoder("vjepa2-tiny", home=home)
    changed = frames.clone()
    changed[:, :, 0] = 255 - changed[:, :, 0]
    assert not torch.allclose(enc.encode(frames), enc.encode(changed))


def test_vjepa2_shrink_options_select_and_pool_tokens(home, frames):
    full = load_encoder("vjepa2-tiny", home=home).encode(frames).reshape(B, V, 4, 4, 4, 64)  # slot, row, col
    last = load_encoder("vjepa2-tiny", home=home, last_tubelet_only=True).encode(frames)
    torch.testing.assert_close(last, full[:, :, -1].reshape(B, -1, 64))
    pooled = load_encoder("vjepa2-tiny", home=home, pool=2).encode(frames)
    assert pooled.shape == (B, V * 4 * 4, 64)
    expected = full.reshape(B, V, 4, 2, 2, 2, 2, 64).mean(dim=(4, 6))  # 2x2 blocks of the 4x4 grid
    torch.testing.assert_close(pooled, expected.reshape(B, -1, 64))


@pytest.mark.parametrize("name", ["dinov2-tiny", "dinov2-reg-tiny"])
def test_dinov2_reads_only_the_last_frame(name, home, frames):
    enc = load_encoder(name, home=home)
    out = enc.encode(frames)
    earlier = frames.clone()
    earlier[:, :, :-1] = 0
    assert torch.equal(enc.encode(earlier), out)
    last = frames.clone()
    last[:, :, -1] = 255 - last[:, :, -1]
    assert not torch.allclose(enc.encode(last), out)


@pytest.mark.parametrize("name,skip", [("dinov2-tiny", 1), ("dinov2-reg-tiny", 1 + 4)])
def test_dinov2_drops_cls_and_register_tokens(name, skip, home, frames):
    from transformers import AutoModel

    enc = load_encoder(name, home=home)
    hf = AutoModel.from_pretrained(tiny_preset_dir(name, home)).eval()
    x = preprocess(frames[:, :, -1].reshape(B * V, 48, 64, 3), enc.spec.preprocessing)
    with torch.no_grad():
        hidden = hf(pixel_values=x).last_hidden_state
    assert hidden.shape[1] == skip + 16
    torch.testing.assert_close(enc.encode(frames), hidden[:, skip:].reshape(B, -1, 64), rtol=0, atol=1e-6)


def test_bad_frames_raise_user_error(home):
    enc = load_encoder("dinov2-tiny", home=home)
    with pytest.raises(UserError, match=r"\[B, V, T, H, W, 3\]"):
        enc.encode(torch.zeros(2, 3, 48, 64, 3, dtype=torch.uint8))
