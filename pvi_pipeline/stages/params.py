"""`pvi-pipeline params`: the paper's parameter breakdown for a method and aux encoder(s).

    pvi-pipeline params --preset groot-n1.5 --method pvi --aux vjepa2-vitg-384
    pvi-pipeline params --all

Everything is built on the meta device (no weights, no memory): the action head and method from
pvi_pipeline.models, the VLM (Eagle 2.5 as in GR00T N1.5: SigLIP so400m incl. its pooling head, the
Linear connector, Qwen3-1.7B truncated to 12 layers + final norm, lm_head counted as its own tensor)
and the aux encoders (V-JEPA2 ViT-g/384 encoder without predictor, DINOv2-giant) from their
transformers configs. `--preset` changes the action head only; VLM and encoder rows are always the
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
    """(parameter count, output width d_E) of a frozen aux encoder, built on the meta device."""
    import torch
    from transformers import Dinov2Config, Dinov2Model, VJEPA2Config, VJEPA2Model

    with torch.device("meta"):
        if name == "vjepa2-vitg-384":  # facebook/vjepa2-vitg-fpc64-384
            cfg = VJEPA2Config(
                hidden_size=1408,
                num_hidden_layers=40,
                num_attention_heads=22,
                mlp_ratio=48 / 11,
                crop_size=384,
            )
            model = VJEPA2Model(cfg)
            count = sum(p.numel() for n, p in model.named_parameters() if n.startswith("encoder."))
        elif name == "dinov2-giant":  # facebook/dinov2-giant
            cfg = Dinov2Config(
                hidden_size=1536,
                num_hidden_layers=40,
                num_attention_heads=24,
                mlp_ratio=4,
                use_swiglu_ffn=True,
                image_size=518,
                patch_size=14,
            )
            count = sum(p.numel() for p in Dinov2Model(cfg).parameters())
        else:
            raise ValueError(f"unknown encoder {name!r}; known: vjepa2-vitg-384, dinov2-giant")
    return count, cfg.hidden_size


@functools.cache
def vlm_params() -> int:
    """GR00T N1.5's Eagle 2.5 VLM (reference §3.1), lm_head counted separately (the paper's 1.655 B)."""
    import torch
    from transformers import Qwen3Config, Qwen3Model, SiglipVisionConfig, SiglipVisionModel

    with torch.device("meta"):
        vision = SiglipVisionModel(
            SiglipVisionConfig(
                hidden_size=1152,
                num_hidden_layers=27,
                num_attention_heads=16,
                intermediate_size=4304,
                patch_size=14,
                image_size=224,
                vision_use_head=True,
            )
        )
        qwen_cfg = Qwen3Config(
            vocab_size=151680,
            hidden_size=2048,
            intermediate_size=6144,
            num_hidden_layers=12,
            num_attention_heads=16,
            num_key_value_heads=8,
            head_dim=128,
            tie_word_embeddings=True,
        )
        llm = Qwen3Model(qwen_cfg)
        mlp1 = torch.nn.Linear(1152, 2048)
    lm_head = qwen_cfg.vocab_size * qwen_cfg.hidden_size
    return sum(p.numel() for m in (vision, llm, mlp1) for p in m.parameters()) + lm_head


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
