"""Action head: N1.5 layout and sizes, padding, flow-matching details, Euler sampling, bf16."""

from __future__ import annotations

import math

import pytest
import torch
from models_helpers import make_batch, tiny_head

from pvi_pipeline.models import ActionHeadConfig, FlowMatchingActionHead
from pvi_pipeline.models import flow_matching as fm
from pvi_pipeline.models.embodiment import sinusoidal_encoding


def test_full_size_counts_match_reference_on_meta():
    with torch.device("meta"):
        head = FlowMatchingActionHead(ActionHeadConfig.preset("groot-n1.5"))
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(head) == 1_068_806_144
    assert count(head.model) == 550_386_688
    assert count(head.vl_self_attention) == 201_433_088
    assert count(head.action_encoder) == 228_212_736
    assert count(head.model.transformer_blocks[0]) == 34_619_904  # cross block
    assert count(head.model.transformer_blocks[1]) == 33_047_040  # self block
    assert len(list(head.buffers())) == 0  # N1.5 saves no buffers


def test_preset_overrides_and_validation():
    cfg = ActionHeadConfig.preset("tiny", backbone_embedding_dim=32)
    assert cfg.backbone_embedding_dim == 32 and cfg.vl_attention_head_dim * cfg.vl_num_attention_heads == 32
    with pytest.raises(ValueError, match="unknown ActionHeadConfig field"):
        ActionHeadConfig.preset("tiny", not_a_field=1)
    with pytest.raises(ValueError, match="known presets"):
        ActionHeadConfig.preset("huge")
    with pytest.raises(ValueError, match="input_embedding_dim"):
        ActionHeadConfig.preset("tiny", attention_head_dim=8)


def test_shapes_padding_and_sequence():
    head = tiny_head().eval()
    batch = make_batch()
    ctx = head.encode_context(batch, training=True)
    assert ctx.state_tokens.shape == (2, 1, 64)
    assert ctx.action.shape == (2, 16, 32) and torch.all(ctx.action[..., 14:] == 0)
    assert ctx.embodiment_id.tolist() == [0, 0]  # default slot
    tau = torch.tensor([0, 500])
    seq = head.sequence(ctx, ctx.action, tau)
    assert seq.shape == (2, 1 + 4 + 16, 64)
    # the position embedding is added to the action tokens only (state and future tokens untouched)
    torch.testing.assert_close(seq[:, 1:5], head.future_tokens.weight[None].expand(2, -1, -1))
    out = head.sample(batch, steps=2, generator=torch.Generator().manual_seed(0))
    assert out.shape == (2, 16, 14)
    with pytest.raises(ValueError, match="state"):
        head.loss({**batch, "state": torch.zeros(2, 13)})


def test_env_state_rides_in_the_padded_state_vector():
    """Low-dim mode: environment_state is concatenated after the state before padding, so a head
    with env_state_dim=E computes what a head reading a (state_dim + E)-wide state computes."""
    batch = make_batch()
    env = torch.randn(2, 3, generator=torch.Generator().manual_seed(5))
    low_dim = tiny_head(env_state_dim=3).eval()
    wide = tiny_head(state_dim=17).eval()  # same seed, same parameter shapes: same weights
    assert sum(p.numel() for p in low_dim.parameters()) == sum(p.numel() for p in tiny_head().parameters())
    noise, t = torch.randn(2, 16, 32, generator=torch.Generator().manual_seed(6)), torch.tensor([0.3, 0.8])
    got, _ = low_dim.loss({**batch, "environment_state": env}, noise=noise, t=t)
    want, _ = wide.loss({**batch, "state": torch.cat([batch["state"], env], -1)}, noise=noise, t=t)
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    with pytest.raises(ValueError, match="environment_state"):
        low_dim.loss(batch)  # missing
    with pytest.raises(ValueError, match=r"state \+\+ environment_state"):
        low_dim.loss({**batch, "environment_state": env[:, :2]})
    # a head without env_state_dim ignores the key: bitwise as before
    plain = tiny_head().eval()
    torch.testing.assert_close(
        plain.loss({**batch, "environment_state": env}, noise=noise, t=t)[0],
        plain.loss(batch, noise=noise, t=t)[0],
        rtol=0,
        atol=0,
    )
    with pytest.raises(ValueError, match="max_state_dim = 64"):
        ActionHeadConfig.preset("tiny", env_state_dim=51)


def test_time_distribution_range_and_shape():
    cfg = ActionHeadConfig.preset("tiny")
    t = fm.sample_time(
        200_000, alpha=1.5, beta=1.0, noise_s=0.999, generator=torch.Generator().manual_seed(0)
    )
    assert t.min() >= (0.999 - 1) / 0.999 - 1e-7 and t.max() <= 1.0
    assert abs(t.mean().item() - (0.999 - 0.6) / 0.999) < 0.003  # E[u] = alpha / (alpha + beta) = 0.6
    # CDF of t: P(t <= x) = 1 - (s (1 - x))^alpha
    for x in (0.1, 0.4, 0.8):
        expected = 1 - (0.999 * (1 - x)) ** 1.5
        assert abs((t <= x).float().mean().item() - expected) < 0.005
    tau = fm.time_bucket(torch.tensor([-0.0009, 0.0, 0.2499, 0.999, 1.0]), cfg.num_timestep_buckets)
    assert tau.dtype == torch.long and tau.tolist() == [0, 0, 249, 999, 1000]


def test_masked_loss_is_normalised_by_mask_sum():
    head = tiny_head().eval()
    batch = make_batch()
    g = torch.Generator().manual_seed(3)
    noise, t = torch.randn(2, 16, 32, generator=g), torch.tensor([0.3, 0.7])
    loss, _ = head.loss(batch, noise=noise, t=t)
    ctx = head.encode_context(batch, training=True)
    x_t = (1 - t[:, None, None]) * noise + t[:, None, None] * ctx.action
    tau = (t * 1000).long()
    pred = head.velocity(ctx, x_t, tau)
    mask = torch.zeros(2, 16, 32)
    mask[:, :, :14] = 1
    mask[0, 12:] = 0
    manual = (((pred - (ctx.action - noise)) ** 2) * mask).sum() / mask.sum()
    torch.testing.assert_close(loss, manual)
    assert mask.sum() == (16 + 12) * 14  # real dims of real steps only
    # an explicit [B, H, A] mask is honoured the same way
    full = batch["action_mask"][:, :, None].expand(2, 16, 14)
    torch.testing.assert_close(head.loss({**batch, "action_mask": full}, noise=noise, t=t)[0], loss)


def test_euler_sampling_matches_manual_loop():
    head = tiny_head().eval()
    batch = make_batch()
    noise = torch.randn(2, 16, 32, generator=torch.Generator().manual_seed(5))
    out = head.sample(batch, steps=4, noise=noise)
    with torch.no_grad():
        ctx = head.encode_context(batch, training=False)
        x = noise.clone()
        for k, tau in enumerate((0, 250, 500, 750)):
            assert int(k / 4 * 1000) == tau
            x = x + 0.25 * head.velocity(ctx, x, torch.full((2,), tau))
    torch.testing.assert_close(out, x[..., :14])


def test_sinusoids_follow_reference_formulas():
    enc = sinusoidal_encoding(torch.tensor([[3.0]]), 8)[0, 0]
    freqs = [math.exp(-i * math.log(1e4) / 4) for i in range(4)]
    expected = [math.sin(3 * f) for f in freqs] + [math.cos(3 * f) for f in freqs]
    torch.testing.assert_close(enc, torch.tensor(expected))
    from pvi_pipeline.models.dit import timestep_sinusoid

    emb = timestep_sinusoid(torch.tensor([7]), 256)[0]
    f = [math.exp(-math.log(1e4) * j / 127) for j in range(128)]
    torch.testing.assert_close(emb[:128], torch.tensor([math.cos(7 * x) for x in f]))  # cos first
    torch.testing.assert_close(emb[128:], torch.tensor([math.sin(7 * x) for x in f]))


def test_vl_mask_ignored_like_n15_unless_enabled():
    batch = make_batch()
    changed = {**batch, "vl_embs": batch["vl_embs"].clone()}
    changed["vl_embs"][1, :2] = 50.0  # only masked-out (padding) tokens change
    noise, t = torch.randn(2, 16, 32, generator=torch.Generator().manual_seed(0)), torch.tensor([0.2, 0.6])
    head = tiny_head().eval()
    assert not torch.equal(head.loss(batch, noise=noise, t=t)[0], head.loss(changed, noise=noise, t=t)[0])
    masked = tiny_head(use_vl_mask=True).eval()
    torch.testing.assert_close(
        masked.loss(batch, noise=noise, t=t)[0], masked.loss(changed, noise=noise, t=t)[0]
    )


def test_embodiment_slots_select_weights():
    head = tiny_head().eval()
    batch = make_batch()
    noise, t = torch.randn(2, 16, 32, generator=torch.Generator().manual_seed(0)), torch.tensor([0.2, 0.6])
    l0 = head.loss(batch, noise=noise, t=t)[0]
    l31 = head.loss({**batch, "embodiment_id": torch.tensor([31, 31])}, noise=noise, t=t)[0]
    assert not torch.equal(l0, l31)
    with pytest.raises(ValueError, match="embodiment_id"):
        head.loss({**batch, "embodiment_id": torch.tensor([0, 32])})


def test_bf16_autocast_loss_close_to_fp32():
    head = tiny_head().eval()
    batch = make_batch()
    noise, t = torch.randn(2, 16, 32, generator=torch.Generator().manual_seed(0)), torch.tensor([0.2, 0.6])
    ref = head.loss(batch, noise=noise, t=t)[0]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low = head.loss(batch, noise=noise, t=t)[0]
    assert low.dtype == torch.float32  # the loss itself is reduced in fp32
    assert abs(low.item() - ref.item()) / ref.item() < 0.03


def test_vl_positions_count_from_the_first_real_token_and_zero_weights_are_the_plain_head():
    batch = make_batch(vl_tokens=6)  # row 1 has two tokens of left padding
    head = tiny_head(vl_positions=8).eval()
    ids = head.vl_position_ids(batch["vl_embs"], batch["vl_mask"])
    assert ids.tolist() == [[0, 1, 2, 3, 4, 5], [0, 0, 0, 1, 2, 3]]
    assert head.vl_position_ids(batch["vl_embs"], None).tolist()[1] == [0, 1, 2, 3, 4, 5]
    noise, t = torch.randn(2, 16, 32, generator=torch.Generator().manual_seed(0)), torch.tensor([0.2, 0.6])
    plain = tiny_head().eval()
    assert "vl_position_embedding.weight" not in dict(plain.named_parameters())  # N1.5's keys unchanged
    plain.load_state_dict({k: v for k, v in head.state_dict().items() if k != "vl_position_embedding.weight"})
    assert not torch.equal(head.loss(batch, noise=noise, t=t)[0], plain.loss(batch, noise=noise, t=t)[0])
    with torch.no_grad():
        head.vl_position_embedding.weight.zero_()
    torch.testing.assert_close(head.loss(batch, noise=noise, t=t)[0], plain.loss(batch, noise=noise, t=t)[0])
    with pytest.raises(ValueError, match="vl_positions=4"):
        tiny_head(vl_positions=4).loss(batch)
    with pytest.raises(ValueError, match="vl_positions must be >= 0"):
        ActionHeadConfig.preset("tiny", vl_positions=-1)


def test_env_state_estimate_is_fed_with_the_state_and_trained_against_the_target():
    batch = make_batch()
    env = torch.randn(2, 3, generator=torch.Generator().manual_seed(5))
    noise, t = torch.randn(2, 16, 32, generator=torch.Generator().manual_seed(6)), torch.tensor([0.3, 0.8])
    head = tiny_head(env_state_estimate=3).eval()
    loss, metrics = head.loss({**batch, "environment_state": env}, noise=noise, t=t)
    with torch.no_grad():
        estimate = head.env_estimator(
            head.process_vl(batch["vl_embs"], None, batch["vl_mask"]), batch["vl_mask"]
        )
    mse = float(((estimate - env) ** 2).mean())
    assert metrics["env_estimate_mse"] == pytest.approx(mse, rel=1e-5)
    assert metrics["loss"] == pytest.approx(metrics["flow_loss"] + mse, rel=1e-5)
    assert float(loss.detach()) == pytest.approx(metrics["loss"])
    # the flow part is what a head reading state ++ estimate computes
    wide = tiny_head(state_dim=17).eval()
    wide.load_state_dict({k: v for k, v in head.state_dict().items() if not k.startswith("env_estimator.")})
    flow, _ = wide.loss({**batch, "state": torch.cat([batch["state"], estimate], -1)}, noise=noise, t=t)
    assert float(flow.detach()) == pytest.approx(metrics["flow_loss"], rel=1e-5)
    with pytest.raises(ValueError, match="training needs batch"):
        head.loss(batch)
    # inference needs no environment state: the policy is vision only
    actions = head.sample(batch, steps=2, generator=torch.Generator().manual_seed(0))
    assert actions.shape == (2, 16, 14) and torch.isfinite(actions).all()
    with pytest.raises(ValueError, match="env_state_estimate"):
        ActionHeadConfig.preset("tiny", env_state_dim=30, env_state_estimate=30)


def test_flat_env_estimator_reads_each_token_in_its_position_slot():
    batch = make_batch(vl_tokens=6)  # row 1 has two tokens of left padding
    head = tiny_head(env_state_estimate=3, env_estimator="flat", vl_positions=8).eval()
    tokens, real = batch["vl_embs"], batch["vl_mask"]
    with torch.no_grad():
        padded = head.env_estimator(tokens, real)
        unpadded = head.env_estimator(tokens[1:, 2:], None)  # row 1's real tokens alone
        shifted = torch.cat([torch.zeros(1, 1, 64), tokens[1:, 2:]], dim=1)  # one slot later
        moved = head.env_estimator(shifted, None)
    torch.testing.assert_close(padded[1:], unpadded)
    assert not torch.allclose(moved, unpadded)  # a token's slot, not only its value, is read
    # it is one linear map of the slots: zero tokens read as its bias
    with torch.no_grad():
        torch.testing.assert_close(
            head.env_estimator(torch.zeros(1, 8, 64), None)[0], head.env_estimator.linear.bias
        )
    env = torch.randn(2, 3, generator=torch.Generator().manual_seed(5))
    loss, metrics = head.train().loss({**batch, "environment_state": env})
    loss.backward()
    assert head.env_estimator.linear.weight.grad.abs().sum() > 0 and metrics["env_estimate_mse"] > 0
    with pytest.raises(ValueError, match="'flat' places the tokens by vl_positions"):
        ActionHeadConfig.preset("tiny", env_state_estimate=3, env_estimator="flat")
    with pytest.raises(ValueError, match="env_estimator must be"):
        ActionHeadConfig.preset("tiny", env_estimator="mean")
