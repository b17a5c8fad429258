"""Injection methods: registry, step-0 equivalence, copy branch, trainable sets, eval mode, checkpoints."""

from __future__ import annotations

import pytest
import torch
from models_helpers import AUX_DIMS, make_batch, tiny_head

from pvi_pipeline.models import list_methods, make_method
from pvi_pipeline.models.dit import DiT

METHODS = ["none", "pvi", "concat", "controlnet", "referencenet", "controlvla"]
ZERO_INIT_EQUIVALENT = ["pvi", "controlnet", "controlvla"]

HEAD_ADAPTERS = (
    "head.state_encoder.",
    "head.action_encoder.",
    "head.action_decoder.",
    "head.position_embedding.",
    "head.future_tokens.",
)
COPY_BLOCKS = ("branch.timestep_encoder.", "branch.transformer_blocks.")
# The trainable set each method is described with (paper §3.5, §4.1, supplementary A).
EXPECTED_TRAINABLE = {
    "none": ("head.",),
    "pvi": (*HEAD_ADAPTERS, "aux_projector.", *COPY_BLOCKS, "injectors."),
    "concat": ("head.", "aux_projector."),
    "controlnet": (*HEAD_ADAPTERS, "aux_projector.", "aux_condition.", *COPY_BLOCKS, "injectors."),
    "referencenet": (*HEAD_ADAPTERS, "head.model.", "aux_projector.", *COPY_BLOCKS, "reference_projectors."),
    "controlvla": ("head.", "aux_projector.", "aux_kv."),
}


def _fixed(batch_size=2):
    g = torch.Generator().manual_seed(11)
    return torch.randn(batch_size, 16, 32, generator=g), torch.tensor([0.15, 0.8])


def test_registry_lists_methods_and_rejects_unknown():
    assert list_methods() == METHODS
    with pytest.raises(ValueError, match="known methods: none, pvi, concat"):
        make_method("lora", tiny_head(), AUX_DIMS)


@pytest.mark.parametrize("method", METHODS)
def test_loss_and_sample_run_with_two_encoders(method):
    policy = make_method(method, tiny_head(), AUX_DIMS)
    batch = make_batch()
    loss, metrics = policy.loss(batch)
    assert loss.ndim == 0 and torch.isfinite(loss) and metrics["loss"] == pytest.approx(loss.item())
    loss.backward()
    assert policy.sample(batch, steps=2).shape == (2, 16, 14)
    if method != "none":
        with pytest.raises(KeyError, match="dinov2"):
            policy.loss({**batch, "aux": {"vjepa2": batch["aux"]["vjepa2"]}})


@pytest.mark.parametrize("method", METHODS)
def test_trainable_set_is_exactly_the_described_one(method):
    policy = make_method(method, tiny_head(), AUX_DIMS)
    names = [n for n, _ in policy.named_parameters()]
    expected = {n for n in names if n.startswith(EXPECTED_TRAINABLE[method])}
    if method in ("pvi", "controlnet", "referencenet"):  # never used by a per-block pathway
        assert not any(n.startswith("branch.proj_out") for n in expected)
    assert {n for n, _ in policy.trainable_named_parameters()} == expected
    if method == "pvi":
        assert (
            sum(n.startswith("injectors.") and n.endswith(".weight") for n in expected) == 4
        )  # one per block
        assert {"aux_projector.proj.vjepa2.weight", "aux_projector.proj.dinov2.weight"} <= expected


@pytest.mark.parametrize("method", ["pvi", "controlnet", "referencenet"])
def test_copy_branch_starts_as_exact_copy_of_main_dit(method):
    head = tiny_head()
    policy = make_method(method, head, AUX_DIMS)
    main, copy = head.model.state_dict(), policy.branch.state_dict()
    assert main.keys() == copy.keys()
    for key in main:
        assert torch.equal(main[key], copy[key]), key
        assert main[key].data_ptr() != copy[key].data_ptr()  # a copy, not shared storage


@pytest.mark.parametrize("method", ZERO_INIT_EQUIVALENT)
def test_zero_init_reproduces_base_head_exactly(method):
    base = tiny_head().eval()
    policy = make_method(method, tiny_head(), AUX_DIMS).eval()
    batch = make_batch()
    noise, t = _fixed()
    assert (
        policy.loss(batch, noise=noise, t=t)[0] - base.loss(batch, noise=noise, t=t)[0]
    ).abs().item() == 0.0
    assert (policy.sample(batch, noise=noise) - base.sample(batch, noise=noise)).abs().max().item() == 0.0
    # in train mode the frozen main DiT keeps dropout off and the branch still adds exact zeros
    if method != "controlvla":
        policy.train()
        assert (
            policy.loss(batch, noise=noise, t=t)[0] - base.loss(batch, noise=noise, t=t)[0]
        ).abs().item() == 0.0


@pytest.mark.parametrize("method", ZERO_INIT_EQUIVALENT)
def test_without_zero_init_outputs_differ(method):
    base = tiny_head().eval()
    policy = make_method(method, tiny_head(), AUX_DIMS, zero_init=False).eval()
    batch, (noise, t) = make_batch(), _fixed()
    assert policy.loss(batch, noise=noise, t=t)[0].item() != base.loss(batch, noise=noise, t=t)[0].item()


# zero-init layers that see a non-zero gradient at step 0, and those that sit behind another zero layer
ZERO_LAYERS = {
    "pvi": (["injectors."], ["aux_projector."]),
    "controlnet": (["injectors."], ["aux_condition."]),
    "controlvla": (["aux_kv.0.to_v.", "aux_kv.2.to_v."], ["aux_kv.0.to_k.", "aux_kv.2.to_k."]),
}


@pytest.mark.parametrize("method", ZERO_INIT_EQUIVALENT)
def test_zero_init_layers_become_nonzero(method):
    policy = make_method(method, tiny_head(), AUX_DIMS).train()
    direct, behind = ZERO_LAYERS[method]
    params = dict(policy.named_parameters())
    pick = lambda prefixes: {n: p for n, p in params.items() if n.startswith(tuple(prefixes))}  # noqa: E731
    assert pick(direct) and pick(behind)
    assert all(torch.all(p == 0) for p in {**pick(direct), **pick(behind)}.values())
    optimizer = torch.optim.AdamW([p for _, p in policy.trainable_named_parameters()], lr=1e-3)
    batch = make_batch()
    policy.loss(batch, generator=torch.Generator().manual_seed(0))[0].backward()
    # step 0: the direct layers get a gradient; the layers behind them get exactly zero
    assert all(p.grad.abs().sum() > 0 for n, p in pick(direct).items() if n.endswith("weight"))
    assert all(p.grad.abs().sum() == 0 for p in pick(behind).values())
    optimizer.step()
    optimizer.zero_grad()
    assert all(p.abs().sum() > 0 for p in pick(direct).values())
    policy.loss(batch, generator=torch.Generator().manual_seed(1))[0].backward()
    optimizer.step()
    assert all(p.abs().sum() > 0 for n, p in pick(behind).items() if n.endswith("weight"))


@pytest.mark.parametrize("method", METHODS)
def test_frozen_modules_stay_in_eval_mode(method):
    policy = make_method(method, tiny_head(), AUX_DIMS).train()
    for name, module in policy.named_modules():
        params = list(module.parameters(recurse=True))
        if params and all(not p.requires_grad for p in params):
            assert not module.training, name
        if any(p.requires_grad for p in module.parameters(recurse=False)):
            assert module.training, name
    if method == "pvi":
        assert not policy.head.model.training and policy.branch.transformer_blocks.training


def test_frozen_vl_stack_runs_without_grad_once_per_batch():
    policy = make_method("pvi", tiny_head(), AUX_DIMS)
    calls = []
    policy.head.vl_self_attention.register_forward_hook(lambda *_: calls.append(1))
    ctx = policy.head.encode_context(make_batch(), training=True)
    assert not ctx.vl_tokens.requires_grad and ctx.state_tokens.requires_grad
    policy.sample(make_batch(), steps=4)
    assert len(calls) == 2  # one per batch, shared by both branches and all Euler steps
    trained = make_method("none", tiny_head(), AUX_DIMS)
    assert trained.head.encode_context(make_batch(), training=True).vl_tokens.requires_grad


@pytest.mark.parametrize("method", ["pvi", "referencenet"])
def test_trainable_state_dict_round_trip(method):
    policy = make_method(method, tiny_head(), AUX_DIMS, freeze_projector=True)
    sd = policy.trainable_state_dict()
    assert "aux_projector.proj.vjepa2.weight" in sd  # frozen but new: stored
    assert not any(k.startswith(("head.vlln", "branch.proj_out")) for k in sd)
    assert sd["aux_projector.proj.vjepa2.weight"].abs().sum() > 0  # a frozen projector is not zero
    other = make_method(method, tiny_head(), AUX_DIMS, freeze_projector=True, seed=7)
    other.load_trainable_state_dict(sd)
    for k, v in other.trainable_state_dict().items():
        assert torch.equal(v, sd[k]), k
    with pytest.raises(ValueError, match="missing"):
        other.load_trainable_state_dict(
            {k: v for k, v in sd.items() if not k.startswith("head.state_encoder")}
        )
    assert policy.base_identity() == other.base_identity()


def test_freeze_projector_keeps_step0_equivalence():
    base = tiny_head().eval()
    policy = make_method("pvi", tiny_head(), AUX_DIMS, freeze_projector=True).eval()
    assert not any(n.startswith("aux_projector") for n, _ in policy.trainable_named_parameters())
    batch, (noise, t) = make_batch(), _fixed()
    assert policy.loss(batch, noise=noise, t=t)[0].item() == base.loss(batch, noise=noise, t=t)[0].item()


def test_gradient_checkpointing_gives_same_gradients():
    batch, (noise, t) = make_batch(), _fixed()
    grads = []
    for ckpt in (False, True):
        policy = make_method(
            "pvi", tiny_head(), AUX_DIMS, zero_init=False, gradient_checkpointing=ckpt
        ).eval()
        assert all(m.gradient_checkpointing == ckpt for m in policy.modules() if isinstance(m, DiT))
        policy.loss(batch, noise=noise, t=t)[0].backward()
        grads.append({n: p.grad.clone() for n, p in policy.trainable_named_parameters()})
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], msg=name)


def test_branch_never_edits_the_base_dit():
    head = tiny_head()
    before = {k: v.clone() for k, v in head.model.state_dict().items()}
    policy = make_method("pvi", head, AUX_DIMS, zero_init=False)
    optimizer = torch.optim.SGD([p for _, p in policy.trainable_named_parameters()], lr=0.1)
    policy.loss(make_batch())[0].backward()
    optimizer.step()
    assert all(torch.equal(before[k], v) for k, v in head.model.state_dict().items())
    assert all(p.grad is None for p in head.model.parameters())


def test_full_size_pvi_runs_on_meta_with_two_encoders():
    from pvi_pipeline.models.params import build_on_meta

    policy = build_on_meta("groot-n1.5", "pvi", {"vjepa2": 1408, "dinov2": 1536})
    m = "meta"
    batch = {
        "state": torch.empty(2, 14, device=m),
        "action": torch.empty(2, 16, 14, device=m),
        "vl_embs": torch.empty(2, 300, 2048, device=m),
        "aux": {
            "vjepa2": torch.empty(2, 6912, 1408, device=m),
            "dinov2": torch.empty(2, 3 * 729, 1536, device=m),
        },
    }
    loss, _ = policy.loss(batch, noise=torch.empty(2, 16, 32, device=m), t=torch.empty(2, device=m))
    assert loss.shape == () and loss.is_meta
    assert policy.sample(batch, noise=torch.empty(2, 16, 32, device=m)).shape == (2, 16, 14)
