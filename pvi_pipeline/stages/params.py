"""`pvi-pipeline params`: the paper's parameter breakdown for a method and aux encoder(s).

    pvi-pipeline params --preset groot-n1.5 --method pvi --aux vjepa2
    pvi-pipeline params --method pvi --aux vjepa2 --aux dinov2     # both encoders
    pvi-pipeline params --all
    pvi-pipeline params --method pvi --aux vjepa2 --aux-positions   # + the position code

Everything is built on the meta device (no weights, no memory): the action head and method from
pvi_pipeline.models; the VLM (Eagle 2.5 as in GR00T N1.5, lm_head counted as its own tensor) and
the aux encoders (V-JEPA2 ViT-g/384 encoder without predictor, DINOv2-giant) from the encoder
presets' configs (`encoders.spec_from_preset`), the same ones extract uses. `--aux` takes the
encoders' feature names, as train does (encoders/names.py); the old preset names and `both`
still work, with a warning. `--preset` changes the action head only; VLM and encoder rows are
always the paper-size models. Read-only: writes nothing.
"""

from __future__ import annotations

import functools
from typing import Any

import typer

# feature name -> the paper-size encoder preset whose config is counted
PAPER_ENCODERS: dict[str, str] = {"vjepa2": "vjepa2-vitg-384", "dinov2": "dinov2-giant"}
# what --all prints side by side
ALL_AUX: list[tuple[str, ...]] = [("vjepa2",), ("dinov2",), ("vjepa2", "dinov2")]


def aux_features(aux: str | list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """The --aux choice as feature names (old preset names and `both` accepted, with a warning)."""
    from pvi_pipeline.encoders.names import feature_names

    return tuple(feature_names([aux] if isinstance(aux, str) else aux, "--aux"))


def aux_label(features: tuple[str, ...]) -> str:
    return " + ".join(features)


@functools.cache
def encoder_params(name: str) -> tuple[int, int]:
    """(parameter count, output width d_E) of a frozen aux encoder preset, from its config alone."""
    from pvi_pipeline.encoders import spec_from_preset

    spec = spec_from_preset(name)  # counted on the meta device; V-JEPA2 without its predictor
    return spec.num_params, spec.width


@functools.cache
def vlm_params() -> int:
    """GR00T N1.5's Eagle 2.5 VLM (docs/reference/groot_n15_action_head.md §3.1) with lm_head counted separately, as the paper
    does (1.655 B): the `vlm-groot-n1.5` preset stops at the final norm, and lm_head is tied."""
    from pvi_pipeline.encoders import spec_from_preset

    spec = spec_from_preset("vlm-groot-n1.5")
    language = spec.config["language"]
    return spec.num_params + language["vocab_size"] * language["hidden_size"]


# The paper's window for --aux-positions grids: 3 camera views, 8 frames (PVI appendix).
PAPER_VIEWS, PAPER_FRAMES = 3, 8


def paper_aux_grids(aux) -> dict[str, list[int]]:
    """{feature: [views, time slots, rows, cols]} of the `aux` features' tokens in the paper's
    window (3 views x 8 frames): e.g. V-JEPA2 ViT-g/384 [3, 4, 24, 24], DINOv2-giant [3, 1, 27, 27]."""
    from pvi_pipeline.encoders import spec_from_preset
    from pvi_pipeline.training.factory import aux_token_grid

    grids = {}
    for feature in aux_features(aux):
        enc = PAPER_ENCODERS[feature]
        spec = spec_from_preset(enc)
        grids[feature] = aux_token_grid(spec, PAPER_FRAMES, spec.tokens(PAPER_FRAMES, PAPER_VIEWS), enc)
    return grids


def breakdown(
    preset: str = "groot-n1.5",
    method: str = "pvi",
    aux: str | list[str] | tuple[str, ...] = ("vjepa2",),
    aux_positions: bool = False,
    **method_kwargs: Any,
) -> dict[str, Any]:
    """param_breakdown of `method` on `preset` with the `aux` encoder features, frozen rows included.

    aux_positions: the position-aware aux projector (`train --aux-positions`) in the paper's
    window; its code counts in the Plug-in branch row.
    """
    from pvi_pipeline.errors import UserError
    from pvi_pipeline.models.params import param_breakdown
    from pvi_pipeline.schemas.run import AUX_METHODS

    aux = aux_features(aux)
    if aux_positions:
        if method not in AUX_METHODS:
            raise UserError(
                f"--aux-positions: method {method!r} has no aux projector to put a position code in "
                f"front of (methods with one: {', '.join(AUX_METHODS)})"
            )
        method_kwargs["aux_grids"] = paper_aux_grids(aux)
    encoders = {feature: encoder_params(PAPER_ENCODERS[feature]) for feature in aux}
    try:
        return param_breakdown(
            preset,
            method=method,
            aux_dims={f: width for f, (_, width) in encoders.items()},
            vlm_params=vlm_params(),
            aux_params={f: count for f, (count, _) in encoders.items()},
            **method_kwargs,
        )
    except ValueError as err:
        raise UserError(str(err)) from err


def positions_note(preset: str, method: str, aux) -> str:
    """What --aux-positions adds to `method` (exact counts: the table rounds to 1e6)."""
    from pvi_pipeline.models.injection import AuxPositions

    aux = aux_features(aux)
    grids = paper_aux_grids(aux)
    widths = {f: encoder_params(PAPER_ENCODERS[f])[1] for f in aux}
    parts = [
        f"{f} [{v} views, {t} time, {h} x {w} patches] -> ({v}+{t}+{h}+{w}) x {widths[f]} = "
        f"{AuxPositions.num_params(grids[f], widths[f]):,}"
        for f, (v, t, h, w) in grids.items()
    ]
    off = breakdown(preset, method, aux)["rows"]["Plug-in branch"]
    on = breakdown(preset, method, aux, aux_positions=True)["rows"]["Plug-in branch"]
    return (
        f"aux positions ({method}, paper window {PAPER_VIEWS} views x {PAPER_FRAMES} frames): "
        f"+{on['total'] - off['total']:,} trainable parameters in Plug-in branch ({'; '.join(parts)}); "
        f"Plug-in branch {off['trainable']:,} | {off['total']:,} -> {on['trainable']:,} | {on['total']:,}"
    )


def command(
    preset: str = typer.Option("groot-n1.5", help="Action-head preset: groot-n1.5 or tiny."),
    method: str = typer.Option(
        "pvi", help="Injection method: none, pvi, concat, controlnet, referencenet, controlvla."
    ),
    aux: list[str] = typer.Option(
        ["vjepa2"],
        "--aux",
        help="Aux encoder by feature name, as in train: vjepa2 (V-JEPA2 ViT-g/384) or dinov2 "
        "(DINOv2-giant); repeat for both.",
    ),
    all_: bool = typer.Option(False, "--all", help="Print every method x encoder side by side."),
    aux_positions: bool = typer.Option(
        False,
        "--aux-positions",
        help="Count the position-aware aux projector (train's default for the aux methods; the "
        "paper's tables, printed without this flag, use its plain projector) in the paper's window "
        "(3 views x 8 frames), with a note of the exact extra parameters; `none` has no projector.",
    ),
) -> None:
    """Print the parameter breakdown (trainable | total, in billions as the paper does; millions when
    the tiny head would round to 0.000 B) in the paper's supplementary layout."""
    from pvi_pipeline.models.injection import list_methods
    from pvi_pipeline.models.params import format_breakdowns
    from pvi_pipeline.schemas.run import AUX_METHODS

    if all_:
        for features in ALL_AUX:
            columns = {
                m: breakdown(preset, m, features, aux_positions=aux_positions and m in AUX_METHODS)
                for m in list_methods()
            }
            extra = ", aux positions on for the aux methods" if aux_positions else ""
            typer.echo(f"\n{preset}, aux = {aux_label(features)} (none uses no aux encoder{extra})")
            typer.echo(format_breakdowns(columns))
            if aux_positions:
                for m in list_methods():
                    if m in AUX_METHODS:
                        typer.echo(positions_note(preset, m, features))
        return
    features = aux_features(aux)
    bd = breakdown(preset, method, features, aux_positions=aux_positions)
    extra = ", aux positions on" if aux_positions else ""
    typer.echo(f"{preset}, method = {method}, aux = {aux_label(features)}{extra}")
    typer.echo(format_breakdowns({f"{method}@{'+'.join(features)}": bd}))
    if aux_positions:
        typer.echo(positions_note(preset, method, features))
