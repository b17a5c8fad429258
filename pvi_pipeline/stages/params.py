"""`pvi-pipeline params`: the paper's parameter breakdown for a method and aux encoder(s).

    pvi-pipeline params --preset groot-n1.5 --method pvi --aux vjepa2-vitg-384
    pvi-pipeline params --all

Everything is built on the meta device (no weights, no memory): the action head and method from
pvi_pipeline.models; the VLM (Eagle 2.5 as in GR00T N1.5, lm_head counted as its own tensor) and
the aux encoders (V-JEPA2 ViT-g/384 encoder without predictor, DINOv2-giant) from the encoder
presets' configs (`encoders.spec_from_preset`), the same ones extract uses. `--preset` changes the action head only; VLM and encoder rows are always the
paper-size models. Read-only: writes nothing.
"""

from __future__ import annotations

import functools
from typing import Any

import typer

# --aux choice -> [(feature name, encoder config name)]
AUX_CHOICES: dict[str, list[tuple[str, str]]] = {
    "vjepa2-vitg-384": [("vjepa2", "vjepa2-vitg-384")],
    "dinov2-giant": [("dinov2", "dinov2-giant")],
    "both": [("vjepa2", "vjepa2-vitg-384"), ("dinov2", "dinov2-giant")],
}


@functools.cache
def encoder_params(name: str) -> tuple[int, int]:
    """(parameter count, output width d_E) of a frozen aux encoder preset, from its config alone."""
    from pvi_pipeline.encoders import spec_from_preset

    spec = spec_from_preset(name)  # counted on the meta device; V-JEPA2 without its predictor
    return spec.num_params, spec.width


@functools.cache
def vlm_params() -> int:
    """GR00T N1.5's Eagle 2.5 VLM (reference §3.1) with lm_head counted separately, as the paper
    does (1.655 B): the `vlm-groot-n1.5` preset stops at the final norm, and lm_head is tied."""
    from pvi_pipeline.encoders import spec_from_preset

    spec = spec_from_preset("vlm-groot-n1.5")
    language = spec.config["language"]
    return spec.num_params + language["vocab_size"] * language["hidden_size"]


def breakdown(
    preset: str = "groot-n1.5", method: str = "pvi", aux: str = "vjepa2-vitg-384", **method_kwargs: Any
) -> dict[str, Any]:
    """param_breakdown of `method` on `preset` with the `aux` encoder choice, frozen rows included."""
    from pvi_pipeline.errors import UserError
    from pvi_pipeline.models.params import param_breakdown

    if aux not in AUX_CHOICES:
        raise UserError(f"--aux {aux!r} is not known; choose one of {', '.join(AUX_CHOICES)}")
    encoders = {feature: encoder_params(enc) for feature, enc in AUX_CHOICES[aux]}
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


def command(
    preset: str = typer.Option("groot-n1.5", help="Action-head preset: groot-n1.5 or tiny."),
    method: str = typer.Option(
        "pvi", help="Injection method: none, pvi, concat, controlnet, referencenet, controlvla."
    ),
    aux: str = typer.Option("vjepa2-vitg-384", help="Aux encoder(s): vjepa2-vitg-384, dinov2-giant or both."),
    all_: bool = typer.Option(False, "--all", help="Print every method x encoder side by side."),
) -> None:
    """Print the parameter breakdown (billions, trainable | total) in the paper's supplementary layout."""
    from pvi_pipeline.models.injection import list_methods
    from pvi_pipeline.models.params import format_breakdowns

    if all_:
        for aux_name in AUX_CHOICES:
            columns = {m: breakdown(preset, m, aux_name) for m in list_methods()}
            typer.echo(f"\n{preset}, aux = {aux_name} (none uses no aux encoder)")
            typer.echo(format_breakdowns(columns))
        return
    typer.echo(f"{preset}, method = {method}, aux = {aux} (billions of parameters)")
    typer.echo(format_breakdowns({f"{method}@{aux}": breakdown(preset, method, aux)}))
