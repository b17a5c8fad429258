"""Position-aware injection (`--aux-positions`): a learned view / time / row / column code added to
each aux encoder's tokens before the projector. Step-0 equivalence kept, order made visible, the
grid matching the encoders' real token order, plumbing through train -> config.json -> load_run,
and the paper's parameter rows unchanged when it is off."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from models_helpers import AUX_DIMS, make_batch, tiny_head

from pvi_pipeline.errors import UserError
from pvi_pipeline.models import make_method
from pvi_pipeline.models.injection import AuxPositions, AuxProjector
from pvi_pipeline.schemas.run import AUX_METHODS, TrainConfig

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import finetune_cfg, shared_base_run, shared_cache  # noqa: E402

ZERO_INIT_EQUIVALENT = ["pvi", "controlnet", "controlvla"]
# make_batch's aux tokens: dinov2 5 tokens, vjepa2 8 tokens
GRIDS = {"dinov2": [5, 1, 1, 1], "vjepa2": [2, 2, 1, 2]}
POSITION_NAMES = {f"aux_projector.positions.{e}.{a}" for e in GRIDS for a in ("view", "time", "row", "col")}


def _fixed(batch_size=2):
    g = torch.Generator().manual_seed(11)
    return torch.randn(batch_size, 16, 32, generator=g), torch.tensor([0.15, 0.8])


# ---- the module -----------------------------------------------------------------------------------


@pytest.mark.parametrize("method", AUX_METHODS)
def test_positions_are_new_trainable_parameters_and_change_nothing_else(method):
    off = make_method(method, tiny_head(), AUX_DIMS)
    on = make_method(method, tiny_head(), AUX_DIMS, aux_grids=GRIDS)
    assert not any("positions" in n for n in off.state_dict())  # off: today's names exactly
    sd_on, sd_off = on.state_dict(), off.state_dict()
    assert set(sd_on) - set(sd_off) == POSITION_NAMES
    assert all(torch.equal(sd_on[k], sd_off[k]) for k in sd_off)  # the same seeded init elsewhere
    assert POSITION_NAMES <= {n for n, _ in on.trainable_named_parameters()}
    assert POSITION_NAMES <= set(on.trainable_state_dict())
    assert on.aux_projector.positions["vjepa2"].col.shape == (2, 24)
    assert 0.005 < on.aux_projector.positions["vjepa2"].view.std().item() < 0.05  # std 0.02 init
    extra = sum(p.numel() for n, p in on.named_parameters() if n in POSITION_NAMES)
    assert extra == AuxPositions.num_params(GRIDS["dinov2"], 20) + AuxPositions.num_params(
        GRIDS["vjepa2"], 24
    )
    assert extra == (5 + 1 + 1 + 1) * 20 + (2 + 2 + 1 + 2) * 24
    # with the code zeroed the policy is the plain one, bit for bit (x + 0 == x)
    with torch.no_grad():
        for n, p in on.named_parameters():
            if n in POSITION_NAMES:
                p.zero_()
    batch, noise = make_batch(), _fixed()[0]
    assert torch.equal(on.eval().sample(batch, noise=noise), off.eval().sample(batch, noise=noise))


@pytest.mark.parametrize("method", ZERO_INIT_EQUIVALENT)
def test_step0_output_equals_base_exactly_with_positions(method):
    base = tiny_head().eval()
    policy = make_method(method, tiny_head(), AUX_DIMS, aux_grids=GRIDS).eval()
    assert all(p.abs().sum() > 0 for p in policy.aux_projector.positions.parameters())  # code is on
    batch, (noise, t) = make_batch(), _fixed()
    assert (
        policy.loss(batch, noise=noise, t=t)[0] - base.loss(batch, noise=noise, t=t)[0]
    ).abs().item() == 0.0
    assert (policy.sample(batch, noise=noise) - base.sample(batch, noise=noise)).abs().max().item() == 0.0
    if method != "controlvla":  # as in test_models_injection: train mode adds exact zeros too
        policy.train()
        assert (
            policy.loss(batch, noise=noise, t=t)[0] - base.loss(batch, noise=noise, t=t)[0]
        ).abs().item() == 0.0


@pytest.mark.parametrize("method", AUX_METHODS)
def test_the_code_learns_within_three_steps(method):
    """Behind the zero-init layers the code gets its first gradient by step 3 (pvi: injectors,
    then projector, then the code), like every other trainable tensor."""
    policy = make_method(method, tiny_head(), AUX_DIMS, aux_grids=GRIDS).train()
    params = dict(policy.named_parameters())
    before = {n: params[n].detach().clone() for n in POSITION_NAMES}
    optimizer = torch.optim.AdamW([p for _, p in policy.trainable_named_parameters()], lr=1e-3)
    for step in range(3):
        optimizer.zero_grad()
        policy.loss(make_batch(), generator=torch.Generator().manual_seed(step))[0].backward()
        optimizer.step()
    assert all(not torch.equal(before[n], params[n]) for n in POSITION_NAMES), method


def test_freeze_projector_freezes_the_linear_and_trains_the_code():
    base = tiny_head().eval()
    policy = make_method("pvi", tiny_head(), AUX_DIMS, aux_grids=GRIDS, freeze_projector=True)
    trainable = {n for n, _ in policy.trainable_named_parameters()}
    assert POSITION_NAMES <= trainable and not any(n.startswith("aux_projector.proj") for n in trainable)
    assert {"aux_projector.proj.vjepa2.weight", *POSITION_NAMES} <= set(policy.trainable_state_dict())
    policy.train()
    assert not policy.aux_projector.proj.training and policy.aux_projector.positions.training
    batch, (noise, t) = make_batch(), _fixed()
    assert (
        policy.eval().loss(batch, noise=noise, t=t)[0].item() == base.loss(batch, noise=noise, t=t)[0].item()
    )


def test_position_code_makes_the_projection_depend_on_token_order():
    g = torch.Generator().manual_seed(3)
    x = {"vjepa2": torch.randn(2, 8, 24, generator=g), "dinov2": torch.randn(2, 5, 20, generator=g)}
    perm = torch.tensor([3, 0, 7, 1, 6, 2, 5, 4])
    shuffled = {**x, "vjepa2": x["vjepa2"][:, perm]}
    plain = AuxProjector(AUX_DIMS, 16, zero=False)
    out, out_perm = plain(x), plain(shuffled)
    # per-token Linear: a permuted input gives the permuted output, an unordered set
    torch.testing.assert_close(out_perm[:, 5:], out[:, 5:][:, perm])
    aware = AuxProjector(AUX_DIMS, 16, zero=False, grids=GRIDS)
    aware.proj.load_state_dict(plain.proj.state_dict())
    out, out_perm = aware(x), aware(shuffled)
    assert (out_perm[:, 5:] - out[:, 5:][:, perm]).abs().max() > 1e-3  # the same token at another place
    torch.testing.assert_close(out_perm[:, :5], out[:, :5])  # dinov2 untouched
    # zero projector (step 0): the code is hidden, order does not show
    zero = AuxProjector(AUX_DIMS, 16, zero=True, grids=GRIDS)
    assert zero(x).abs().max() == 0 and zero(shuffled).abs().max() == 0
    with pytest.raises(ValueError, match=r"has 7 tokens.*\[2, 2, 1, 2\] = 8 tokens"):
        aware({**x, "vjepa2": x["vjepa2"][:, :7]})
    with pytest.raises(ValueError, match="grids are given for"):
        AuxProjector(AUX_DIMS, 16, zero=False, grids={"vjepa2": [2, 2, 1, 2]})


def test_policy_output_sees_token_order_only_with_positions():
    batch, (noise, _) = make_batch(), _fixed()
    perm = torch.tensor([3, 0, 7, 1, 6, 2, 5, 4])
    shuffled = {**batch, "aux": {**batch["aux"], "vjepa2": batch["aux"]["vjepa2"][:, perm]}}
    for grids in (None, GRIDS):
        policy = make_method("pvi", tiny_head(), AUX_DIMS, zero_init=False, aux_grids=grids).eval()
        a, b = policy.sample(batch, noise=noise), policy.sample(shuffled, noise=noise)
        if grids is None:  # cross-attention over an unordered set of tokens
            torch.testing.assert_close(a, b, rtol=0, atol=1e-5)
        else:
            assert (a - b).abs().max() > 1e-4


def test_methods_without_a_projector_refuse_grids():
    with pytest.raises(ValueError, match="no aux projector"):
        make_method("none", tiny_head(), AUX_DIMS, aux_grids=GRIDS)
    with pytest.raises(ValueError, match=r"\[views, time, rows, cols\]"):
        make_method("pvi", tiny_head(), AUX_DIMS, aux_grids={"dinov2": [5, 1, 1], "vjepa2": [2, 2, 1, 2]})


def test_full_size_positions_on_meta():
    from pvi_pipeline.models.params import build_on_meta

    policy = build_on_meta("groot-n1.5", "pvi", {"vjepa2": 1408}, aux_grids={"vjepa2": [3, 4, 24, 24]})
    pos = policy.aux_projector.positions["vjepa2"]
    assert pos.view.is_meta and pos.num_tokens == 6912
    assert sum(p.numel() for p in pos.parameters()) == 55 * 1408 == 77_440


# ---- the grid is the encoders' real token order ------------------------------------------------------


def _one_hot_index(grid, v, t, h, w) -> int:
    """Flat token index AuxPositions gives to (v, t, h, w): read off its code, not recomputed."""
    pos = AuxPositions(grid, 4, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        for p in pos.parameters():
            p.zero_()
        pos.view[v, 0] = pos.time[t, 1] = pos.row[h, 2] = pos.col[w, 3] = 1.0
    hits = (pos.code() == 1.0).all(dim=1).nonzero().flatten().tolist()
    assert len(hits) == 1
    return hits[0]


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    return tmp_path_factory.mktemp("pvi_home")


def test_grid_matches_vjepa2_token_order(home):
    from pvi_pipeline.encoders import load_encoder
    from pvi_pipeline.training.factory import aux_token_grid

    enc = load_encoder("vjepa2-tiny", home=home)
    V, T, crop, patch = 2, 4, enc.spec.preprocessing.crop, enc.spec.patch_size  # 2 tubelets of 2 frames
    x = torch.randn(1, V, T, 3, crop, crop, generator=torch.Generator().manual_seed(0))
    out = enc.encode_preprocessed(x)
    grid = aux_token_grid(enc.spec.to_dict(), T, out.shape[1])
    assert grid == [2, 2, 4, 4]
    # views: changing view 1 changes exactly the second half of the tokens
    y = x.clone()
    y[:, 1] += 1.0
    diff = (enc.encode_preprocessed(y) - out).abs().amax(dim=-1)[0]
    half = out.shape[1] // 2
    assert diff[:half].max() == 0 and (diff[half:] > 0).all()
    # time, row, col: one patch of one tubelet changes exactly one patch-embedding token
    seen = []
    handle = enc.model.embeddings.register_forward_hook(lambda m, i, o: seen.append(o.detach().clone()))
    try:
        for v, t, h, w in [(1, 1, 2, 3), (0, 1, 0, 2), (1, 0, 3, 0)]:
            z = x.clone()
            z[:, v, 2 * t : 2 * t + 2, :, h * patch : (h + 1) * patch, w * patch : (w + 1) * patch] += 1.0
            seen.clear()
            enc.encode_preprocessed(x)
            enc.encode_preprocessed(z)
            a, b = (s.reshape(-1, s.shape[-1]) for s in seen)  # [B·V, slots·g², d] -> [V·slots·g², d]
            changed = ((a - b).abs().amax(dim=-1) > 0).nonzero().flatten().tolist()
            assert changed == [_one_hot_index(grid, v, t, h, w)], (v, t, h, w)
    finally:
        handle.remove()
    # the shrink options: one slot (newest tubelet), a pooled grid
    last = load_encoder("vjepa2-tiny", home=home, last_tubelet_only=True)
    assert aux_token_grid(last.spec, T, last.encode_preprocessed(x).shape[1]) == [2, 1, 4, 4]
    pooled = load_encoder("vjepa2-tiny", home=home, pool=2)
    assert aux_token_grid(pooled.spec, T, pooled.encode_preprocessed(x).shape[1]) == [2, 2, 2, 2]


def test_grid_matches_dinov2_token_order(home):
    from pvi_pipeline.encoders import load_encoder
    from pvi_pipeline.training.factory import aux_token_grid

    enc = load_encoder("dinov2-tiny", home=home)
    V, T, crop, patch = 2, 3, enc.spec.preprocessing.crop, enc.spec.patch_size
    x = torch.randn(1, V, T, 3, crop, crop, generator=torch.Generator().manual_seed(0))
    grid = aux_token_grid(enc.spec.to_dict(), T, enc.encode_preprocessed(x).shape[1])
    assert grid == [2, 1, 4, 4]  # the current frame only
    seen = []
    hook = enc.model.embeddings.patch_embeddings.register_forward_hook(lambda m, i, o: seen.append(o.clone()))
    try:
        z = x.clone()
        z[:, 1, -1, :, 1 * patch : 2 * patch, 3 * patch : 4 * patch] += 1.0  # view 1, row 1, col 3
        enc.encode_preprocessed(x)
        enc.encode_preprocessed(z)
    finally:
        hook.remove()
    a, b = (s.reshape(-1, s.shape[-1]) for s in seen)
    changed = ((a - b).abs().amax(dim=-1) > 0).nonzero().flatten().tolist()
    assert changed == [_one_hot_index(grid, 1, 0, 1, 3)]


def test_grid_errors_are_user_errors():
    from pvi_pipeline.encoders import spec_from_preset
    from pvi_pipeline.training.factory import aux_token_grid

    spec = spec_from_preset("vjepa2-vitg-384")
    assert aux_token_grid(spec, 8, 3 * 2304) == [3, 4, 24, 24]
    with pytest.raises(UserError, match=r"c.zarr: 'vjepa2'.*6900 cached tokens.*4 time slots x 24 x 24"):
        aux_token_grid(spec.to_dict(), 8, 6900, where="c.zarr: 'vjepa2'")
    with pytest.raises(UserError, match="does not describe its token layout"):
        aux_token_grid({"name": "vjepa2", "identity": "synthetic-vjepa2"}, 8, 6912)


# ---- train / load_run / CLI --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def demo_cache(tmp_path_factory) -> Path:
    return shared_cache(tmp_path_factory)


@pytest.fixture(scope="module")
def base_run(tmp_path_factory) -> Path:
    return shared_base_run(tmp_path_factory)


def _cfg(cache, out, **kw) -> TrainConfig:
    return finetune_cfg(cache, out, **kw)


def test_train_with_positions_saves_and_load_run_reloads_bit_exactly(demo_cache, base_run, tmp_path):
    from pvi_pipeline.training import distributed
    from pvi_pipeline.training.loop import train_loop
    from pvi_pipeline.training.run import load_run, write_record
    from pvi_pipeline.training.session import build_policy, make_loader, prepare

    out = tmp_path / "pos"
    cfg = _cfg(demo_cache, out, init=str(base_run), aux_positions=True)
    prepared = prepare(cfg)
    record = prepared.record
    # the shared cache: vjepa2-tiny over 3 views, 2-frame windows (one tubelet), 4 x 4 patches
    assert record.aux_grids == {"vjepa2": [3, 1, 4, 4]}
    built = build_policy(cfg, prepared, rank=0, device=torch.device("cpu"))
    names = {f"aux_projector.positions.vjepa2.{a}" for a in ("view", "time", "row", "col")}
    params = dict(built.policy.named_parameters())
    before = {n: params[n].detach().clone() for n in names}
    out.mkdir()
    write_record(out, record)
    loader = make_loader(cfg, record, distributed.DistInfo())
    try:
        train_loop(
            built.policy,
            built.trainable,
            loader,
            cfg,
            out,
            save_weights=built.save_weights,
            checkpoint_metadata={"base_identity": record.base.identity or ""},
            progress=False,
        )
    finally:
        loader.close()
    # zero-init chain: injectors (step 1), projector (step 2), then the code behind it (step 3)
    assert all(not torch.equal(before[n], params[n]) for n in names)
    assert json.loads((out / "config.json").read_text())["aux_grids"] == {"vjepa2": [3, 1, 4, 4]}

    run = load_run(out)
    trained, loaded = built.policy.eval().state_dict(), run.policy.state_dict()
    assert trained.keys() == loaded.keys() and names <= set(loaded)
    assert all(torch.equal(trained[k], loaded[k]) for k in trained)
    batch = make_batch(aux_dims={})
    batch["vl_embs"] = torch.randn(2, 6, record.head["backbone_embedding_dim"])
    batch["aux"] = {"vjepa2": torch.randn(2, 48, record.aux_dims["vjepa2"])}
    noise = _fixed()[0]
    assert torch.equal(built.policy.sample(batch, noise=noise), run.policy.sample(batch, noise=noise))
    # the report's parameter table counts the code: the branch row holds every trainable parameter
    from pvi_pipeline.evaluation.report import run_param_breakdown

    counted = run_param_breakdown(out)["total"]["trainable"]
    assert counted == sum(p.numel() for _, p in built.trainable)

    # a record that claims positions but lost its grids is refused, not rebuilt plain
    broken = json.loads((out / "config.json").read_text())
    broken["aux_grids"] = {}
    (out / "config.json").write_text(json.dumps(broken))
    with pytest.raises(UserError, match="aux_grids"):
        load_run(out)


def test_aux_positions_option_checks(demo_cache, base_run, tmp_path):
    import typer
    from typer.testing import CliRunner

    from pvi_pipeline.stages.train import command

    for method in ("base", "none"):
        init = None if method == "base" else str(base_run)
        with pytest.raises(ValueError, match="--aux-positions.*has none"):
            _cfg(demo_cache, tmp_path / method, method=method, init=init, aux_positions=True)
    app = typer.Typer()
    app.command("train")(command)
    app.command("noop")(lambda: None)
    args = ["train", "--cache", str(demo_cache), "--method", "none", "--init", str(base_run)]
    res = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "n"), "--aux-positions"])
    assert isinstance(res.exception, UserError) and "--aux-positions" in str(res.exception)
    assert not (tmp_path / "n").exists()
    assert "--aux-positions" in CliRunner().invoke(app, ["train", "--help"]).output
    off = _cfg(demo_cache, tmp_path / "off", init=str(base_run))
    from pvi_pipeline.training.session import prepare

    assert off.aux_positions is False and prepare(off).record.aux_grids == {}


def test_train_command_defaults_to_positions_for_aux_methods(demo_cache, base_run, tmp_path, monkeypatch):
    """`train` turns the code on for the aux methods (measured default), --plain-projector off."""
    import typer
    from typer.testing import CliRunner

    from pvi_pipeline.stages.train import command
    from pvi_pipeline.training import session

    seen: list[TrainConfig] = []
    done = SimpleNamespace(already_complete=True, step=0, checkpoint=SimpleNamespace(path=tmp_path))

    def record_only(cfg, **kw):
        seen.append(cfg)
        return done

    monkeypatch.setattr(session, "train", record_only)
    app = typer.Typer()
    app.command("train")(command)
    app.command("noop")(lambda: None)
    base = ["train", "--cache", str(demo_cache), "--init", str(base_run), "--out", str(tmp_path / "r")]
    for extra in (["--method", "pvi"], ["--method", "pvi", "--plain-projector"], ["--method", "none"]):
        res = CliRunner().invoke(app, [*base, *extra])
        assert res.exit_code == 0, res.output
    assert [c.aux_positions for c in seen] == [True, False, False]
    assert "--plain-projector" in CliRunner().invoke(app, ["train", "--help"]).output


def test_cache_without_token_layout_is_refused():
    """A cache whose encoder spec cannot say where its tokens came from (a synthetic cache): a
    UserError naming the cache and the feature."""
    from pvi_pipeline.training.session import _aux_grids

    class Fake:
        path = "fake.zarr"
        window = {"num_frames": 2}
        encoders = {"vjepa2": {"name": "vjepa2", "identity": "synthetic-vjepa2"}}
        features = {"vjepa2": ((48, 64), "float32")}

    with pytest.raises(UserError, match=r"fake.zarr: 'vjepa2'.*token layout"):
        _aux_grids([Fake()], ["vjepa2"])


# ---- params ----------------------------------------------------------------------------------------


def test_params_rows_unchanged_when_off_and_the_code_counted_when_on():
    import typer
    from typer.testing import CliRunner

    from pvi_pipeline.models.params import ROWS
    from pvi_pipeline.stages import params as params_stage

    off = params_stage.breakdown("groot-n1.5", "pvi", "vjepa2-vitg-384")
    assert off["rows"]["Plug-in branch"] == {"trainable": 584_750_080, "total": 591_045_632}  # the paper's
    on = params_stage.breakdown("groot-n1.5", "pvi", "vjepa2-vitg-384", aux_positions=True)
    for row in ROWS:
        extra = 77_440 if row == "Plug-in branch" else 0  # (3 + 4 + 24 + 24) x 1408
        assert on["rows"][row] == {k: v + extra for k, v in off["rows"][row].items()}, row
    both = params_stage.breakdown("groot-n1.5", "controlnet", "both", aux_positions=True)
    both_off = params_stage.breakdown("groot-n1.5", "controlnet", "both")
    assert both["total"]["total"] - both_off["total"]["total"] == 77_440 + (3 + 1 + 27 + 27) * 1536
    with pytest.raises(UserError, match="--aux-positions: method 'none'"):
        params_stage.breakdown("groot-n1.5", "none", "vjepa2-vitg-384", aux_positions=True)

    app = typer.Typer()
    app.command("params")(params_stage.command)
    app.command("other")(lambda: None)
    plain = CliRunner().invoke(app, ["params", "--method", "pvi"])
    assert plain.exit_code == 0 and "aux positions" not in plain.output
    res = CliRunner().invoke(app, ["params", "--method", "pvi", "--aux-positions"])
    assert res.exit_code == 0, res.output
    assert "+77,440 trainable parameters" in res.output
    assert "584,750,080 | 591,045,632 -> 584,827,520 | 591,123,072" in res.output
