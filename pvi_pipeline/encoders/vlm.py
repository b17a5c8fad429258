"""Frozen VLM embeddings following GR00T N1.5's Eagle 2.5 backbone (docs/reference/groot_n15_action_head.md §3).

Recipe: each view's current frame -> SigLIP vision tower (`SiglipVisionModel.last_hidden_state`,
post-layernorm; 256 tokens at 224 px / patch 14) -> connector `mlp1` = one Linear(1152 -> 2048),
no pixel shuffle -> written over the `<IMG_CONTEXT>` token embeddings of the prompt -> the first
`select_layer` (12) Qwen3 decoder layers -> the final RMSNorm (`Qwen3Model.last_hidden_state`,
which is hidden_states[12] under transformers 4.51 semantics) -> [B, S, 2048].

Prompt (Qwen3 chat template, one user turn, all images first, then the raw instruction, as
GR00TTransform builds it; left padded):
    <|im_start|>user\\n<image 1><img><IMG_CONTEXT>*n</img>...<image V><img>...</img>{instruction}
    <|im_end|>\\n<|im_start|>assistant\\n
S is fixed (`max_tokens` in the config) so the cache stores fixed-shape arrays; an instruction
longer than the room left is truncated with a warning. Rows of padding are zero in the output and
False in the mask. RoPE makes real-token outputs independent of how much left padding precedes
them (up to float rounding), so a fixed S changes nothing for them.

Frames are resized to `image_size` x `image_size` whole (GR00T's VideoResize, no crop) and
normalized with mean = std = 0.5 (SigLIP).

Folder format (what `save_vlm` writes and `load_vlm` reads):
    config.json          {"model_type": "pvi_eagle_vlm", num_views, image_size, max_tokens, select_layer, ...}
    vision_model/        SiglipVisionModel.save_pretrained
    language_model/      Qwen3Model.save_pretrained (may hold more layers; the first select_layer load)
    mlp1.safetensors     connector weights ("0.weight", "0.bias")
    tokenizer/           PreTrainedTokenizerFast.save_pretrained
Module names inside `EagleBackbone` mirror the N1.5 checkpoint (`backbone.eagle_model.` +
`vision_model.vision_model.*`, `mlp1.0.*`, `language_model.model.*`).
"""

from __future__ import annotations

import hashlib
import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from pvi_pipeline.encoders.preprocessing import as_uint8_tensor, preprocess
from pvi_pipeline.encoders.presets import (
    checkpoint_dir,
    materialize,
    quiet_transformers,
    read_config,
    seeded,
)
from pvi_pipeline.encoders.spec import Preprocessing, SpecDict, identity_hash, weights_digest
from pvi_pipeline.errors import UserError
from pvi_pipeline.schemas.keys import VIEWS

MODEL_TYPE = "pvi_eagle_vlm"
IMG_CONTEXT = "<IMG_CONTEXT>"
PAD, UNK = "[PAD]", "[UNK]"
CHAT_TOKENS = ["<|im_start|>", "<|im_end|>", "<img>", "</img>", IMG_CONTEXT]

# Words of the tiny tokenizer: the chat roles plus manipulation vocabulary covering the task
# instructions of the ALOHA suite and similar bimanual tasks. Anything else becomes [UNK].
TINY_WORDS = """
user assistant system
a an the this that these those it its and or then next after before while with without of to
into onto in on at from by for up down off out over under inside outside between through back
left right both each other one two three first second last top bottom front side middle center
arm arms hand hands gripper grippers robot wrist camera
pick place put lift lower raise hold grasp grab release drop move push pull slide rotate turn
flip fold unfold open close insert remove take give hand transfer pass stack unstack pour wipe
clean sort align fit attach detach hang lay set bring carry reach touch press
cube block bar button buttons box peg socket hole slot cup mug bowl plate bottle lid cap container tray basket
drawer door handle cloth towel shirt rope cable ball can tape marker pen battery screw
red green blue yellow black white orange purple pink brown gray small large big tiny long short
table surface shelf bin target goal position location area region edge corner
hold keep level steady upright until so as when then finally carefully gently quickly slowly together same other
""".split()
PUNCTUATION = [".", ",", ";", ":", "!", "?", "'", '"', "-", "(", ")"]


def image_tag(i: int) -> str:
    return f"<image {i}>"


def build_word_tokenizer(num_views: int, words: list[str] = TINY_WORDS):
    """A `PreTrainedTokenizerFast` over a fixed word list (tokenizers WordLevel), built offline.

    Lowercases, splits on whitespace and punctuation; unknown words -> [UNK]; pads on the left.
    """
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    special = [PAD, UNK, *CHAT_TOKENS, *(image_tag(i + 1) for i in range(num_views))]
    vocab: dict[str, int] = {}
    for tok in [*special, *PUNCTUATION, *words]:
        vocab.setdefault(tok, len(vocab))
    tok = Tokenizer(models.WordLevel(vocab, unk_token=UNK))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.add_special_tokens(special)
    return PreTrainedTokenizerFast(tokenizer_object=tok, unk_token=UNK, pad_token=PAD, padding_side="left")


# ---- presets (configs as dicts, so specs need no weights) -----------------------------------------

# GR00T N1.5 (nvidia/GR00T-N1.5-3B) backbone sizes, docs/reference/groot_n15_action_head.md §3.
VLM_GROOT_N15: dict[str, Any] = {
    "model_type": MODEL_TYPE,
    "num_views": len(VIEWS),
    "image_size": 224,
    "max_tokens": 896,
    "select_layer": 12,
    "image_mean": [0.5, 0.5, 0.5],
    "image_std": [0.5, 0.5, 0.5],
    "vision": {
        "model_type": "siglip_vision_model",
        "hidden_size": 1152,
        "intermediate_size": 4304,
        "num_hidden_layers": 27,
        "num_attention_heads": 16,
        "image_size": 224,
        "patch_size": 14,
        "hidden_act": "gelu_pytorch_tanh",
        "layer_norm_eps": 1e-6,
        "vision_use_head": True,
    },
    "language": {
        "model_type": "qwen3",
        "vocab_size": 151680,
        "hidden_size": 2048,
        "intermediate_size": 6144,
        "num_hidden_layers": 28,
        "num_attention_heads": 16,
        "num_key_value_heads": 8,
        "head_dim": 128,
        "rms_norm_eps": 1e-6,
        "rope_parameters": {"rope_type": "default", "rope_theta": 1000000.0},
        "tie_word_embeddings": True,
        "max_position_embeddings": 40960,
    },
}

VLM_TINY: dict[str, Any] = {
    **VLM_GROOT_N15,
    "image_size": 64,
    "max_tokens": 96,
    "select_layer": 2,
    "vision": {
        **VLM_GROOT_N15["vision"],
        "hidden_size": 64,
        "intermediate_size": 128,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
        "image_size": 64,
        "patch_size": 16,
    },
    "language": {
        **VLM_GROOT_N15["language"],
        "vocab_size": 0,  # set from the tokenizer when built
        "hidden_size": 64,
        "intermediate_size": 128,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
        "num_key_value_heads": 2,
        "head_dim": 16,
        "max_position_embeddings": 512,
    },
}

VLM_PRESETS = {"vlm-tiny": (VLM_TINY, True), "vlm-groot-n1.5": (VLM_GROOT_N15, False)}
VLM_SEED = 0
VLM_HF_REPO = "nvidia/GR00T-N1.5-3B"


@dataclass(frozen=True)
class VLMSpec(SpecDict):
    """The VLM's identity and output geometry: emb [B, max_tokens, width] + mask [B, max_tokens].

    image_tokens_per_view: vision tokens per image ((image_size / patch)^2, no pixel shuffle)
    num_params: vision (incl. its unused pooling head) + connector + embeddings + kept layers + norm
    """

    name: str
    model_type: str
    preset: str
    checkpoint: str
    identity: str
    preprocessing: Preprocessing
    num_views: int
    image_tokens_per_view: int
    max_tokens: int
    select_layer: int
    width: int
    out_dtype: str
    num_params: int = 0
    config: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)


def _preprocessing(config: dict[str, Any]) -> Preprocessing:
    size = int(config["image_size"])
    return Preprocessing(
        short_side=size,
        crop=size,
        mean=tuple(config["image_mean"]),
        std=tuple(config["image_std"]),
        mode="resize_square",
    )


def _make_spec(config: dict[str, Any], **fields: Any) -> VLMSpec:
    vision = config["vision"]
    return VLMSpec(
        name="vlm",
        model_type=MODEL_TYPE,
        preprocessing=_preprocessing(config),
        num_views=int(config["num_views"]),
        image_tokens_per_view=(vision["image_size"] // vision["patch_size"]) ** 2,
        max_tokens=int(config["max_tokens"]),
        select_layer=int(config["select_layer"]),
        width=int(config["language"]["hidden_size"]),
        config=config,
        **fields,
    )


# ---- the assembly -------------------------------------------------------------------------------


class _LanguageModel(nn.Module):
    """Holder so parameter names read `language_model.model.*`, as in the N1.5 checkpoint."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model


class EagleBackbone(nn.Module):
    """SigLIP -> Linear connector -> image embeddings over <IMG_CONTEXT> -> truncated Qwen3 + norm."""

    def __init__(self, vision_model: nn.Module, language_model: nn.Module, img_context_id: int):
        super().__init__()
        self.vision_model = vision_model  # SiglipVisionModel
        d_vision = vision_model.config.hidden_size
        d_text = language_model.config.hidden_size
        self.mlp1 = nn.Sequential(nn.Linear(d_vision, d_text))  # "1mlp", no pixel shuffle ("nops")
        self.language_model = _LanguageModel(language_model)  # Qwen3Model, select_layer layers
        self.img_context_id = img_context_id

    def forward(
        self, pixel_values: torch.Tensor, input_ids: torch.Tensor, attention_mask: torch.Tensor
    ) -> torch.Tensor:
        """pixel_values [B·V, 3, h, w], input_ids / attention_mask [B, S] -> hidden [B, S, D]."""
        vit = self.vision_model(pixel_values=pixel_values).last_hidden_state  # [B·V, n, D_vision]
        image_embeds = self.mlp1(vit)  # [B·V, n, D]
        lm = self.language_model.model
        embeds = lm.get_input_embeddings()(input_ids)  # [B, S, D]
        slots = (input_ids == self.img_context_id).unsqueeze(-1)  # [B, S, 1]
        # Row-major fill: sample b's views in order, each view's n tokens in order.
        embeds = embeds.masked_scatter(slots, image_embeds.to(embeds.dtype))
        return lm(inputs_embeds=embeds, attention_mask=attention_mask).last_hidden_state  # after norm


class VLMEncoder(nn.Module):
    """Frozen VLM: (current frame of each view, instruction) -> embeddings [B, S, D] + mask [B, S]."""

    def __init__(self, backbone: EagleBackbone, tokenizer: Any, spec: VLMSpec):
        super().__init__()
        self.backbone = backbone.eval().requires_grad_(False)
        self.tokenizer = tokenizer
        self.spec = spec
        n, v = spec.image_tokens_per_view, spec.num_views
        images = "".join(f"{image_tag(i + 1)}<img>{IMG_CONTEXT * n}</img>" for i in range(v))
        self._prefix = self._ids(f"<|im_start|>user\n{images}")
        self._suffix = self._ids("<|im_end|>\n<|im_start|>assistant\n")
        if self._prefix.count(backbone.img_context_id) != n * v:
            raise UserError(f"VLM tokenizer: {IMG_CONTEXT} must be one token; check the tokenizer folder")
        self.max_text_tokens = spec.max_tokens - len(self._prefix) - len(self._suffix)
        if self.max_text_tokens < 1:
            raise UserError(
                f"VLM config field max_tokens={spec.max_tokens} leaves no room for the instruction "
                f"after {len(self._prefix) + len(self._suffix)} prompt tokens"
            )

    def _ids(self, text: str) -> list[int]:
        return list(self.tokenizer(text, add_special_tokens=False)["input_ids"])

    @property
    def width(self) -> int:
        return self.spec.width

    @property
    def max_tokens(self) -> int:
        return self.spec.max_tokens

    @property
    def out_dtype(self) -> torch.dtype:
        return getattr(torch, self.spec.out_dtype)

    @property
    def device(self) -> torch.device:
        return next(self.backbone.parameters()).device

    @property
    def input_dtype(self) -> torch.dtype:
        """The dtype the forward casts its pixels to (the weights')."""
        return next(self.backbone.parameters()).dtype

    def train(self, mode: bool = True) -> VLMEncoder:
        return super().train(False)

    def tokenize(self, instructions: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Prompts -> input_ids [B, S] (left padded) and mask bool [B, S]."""
        s = self.spec.max_tokens
        pad_id = self.tokenizer.pad_token_id
        ids = torch.full((len(instructions), s), pad_id, dtype=torch.long)
        mask = torch.zeros((len(instructions), s), dtype=torch.bool)
        for i, text in enumerate(instructions):
            words = self._ids(text)
            if len(words) > self.max_text_tokens:
                warnings.warn(
                    f"VLM: instruction {text[:60]!r} has {len(words)} tokens; keeping the first "
                    f"{self.max_text_tokens} (max_tokens={s})",
                    stacklevel=3,
                )
                words = words[: self.max_text_tokens]
            row = self._prefix + words + self._suffix
            ids[i, s - len(row) :] = torch.tensor(row)
            mask[i, s - len(row) :] = True
        return ids, mask

    @torch.no_grad()
    def encode(self, images: torch.Tensor, instructions: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """uint8 images [B, V, H, W, 3] (current frame per view) + B instructions ->
        (emb [B, S, D] in out_dtype, zero on padding; mask bool [B, S], True for real tokens)."""
        images = as_uint8_tensor(images, 5, "[B, V, H, W, 3]", "vlm images")
        b, v, h, w, _ = images.shape
        pixels = self.preprocess(images.reshape(b * v, h, w, 3))
        return self.encode_preprocessed(pixels.reshape(b, v, *pixels.shape[1:]), instructions)

    @torch.no_grad()
    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 images [N, H, W, 3] -> float [N, 3, s, s] on the model's device (per image, so
        extract can preprocess a whole episode at once with the same result as `encode`)."""
        return preprocess(images.to(self.device, non_blocking=True), self.spec.preprocessing)

    @torch.no_grad()
    def encode_preprocessed(
        self, pixels: torch.Tensor, instructions: list[str]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """float [B, V, 3, s, s] from `preprocess` + B instructions -> (emb [B, S, D], mask [B, S])."""
        b, v = pixels.shape[:2]
        if v != self.spec.num_views:
            raise UserError(f"vlm images: {v} views given, the VLM prompt is built for {self.spec.num_views}")
        if len(instructions) != b:
            raise UserError(f"vlm instructions: {len(instructions)} given for a batch of {b}")
        ids, mask = self.tokenize(list(instructions))
        ids, mask = ids.to(self.device), mask.to(self.device)
        hidden = self.backbone(pixels.flatten(0, 1).to(self.input_dtype), ids, mask.long())  # [B, S, D]
        hidden = torch.where(
            mask.unsqueeze(-1), hidden, torch.zeros((), dtype=hidden.dtype, device=hidden.device)
        )
        return hidden, mask


# ---- folders: write, load, spec ------------------------------------------------------------------


def _sub_configs(config: dict[str, Any], select_layer: int | None = None):
    from transformers import Qwen3Config, SiglipVisionConfig

    vision = SiglipVisionConfig(**{k: v for k, v in config["vision"].items() if k != "model_type"})
    language_kwargs = {k: v for k, v in config["language"].items() if k != "model_type"}
    if select_layer is not None:
        language_kwargs["num_hidden_layers"] = select_layer
        if language_kwargs.get("layer_types"):  # saved configs list one type per layer
            language_kwargs["layer_types"] = language_kwargs["layer_types"][:select_layer]
    return vision, Qwen3Config(**language_kwargs)


def save_vlm(backbone: EagleBackbone, tokenizer: Any, config: dict[str, Any], folder: Path) -> None:
    """Write the folder format described in the module docstring."""
    from safetensors.torch import save_file

    folder = Path(folder)
    with quiet_transformers():
        backbone.vision_model.save_pretrained(folder / "vision_model")
        backbone.language_model.model.save_pretrained(folder / "language_model")
        tokenizer.save_pretrained(folder / "tokenizer")
    save_file({k: v.contiguous() for k, v in backbone.mlp1.state_dict().items()}, folder / "mlp1.safetensors")
    top = {k: v for k, v in config.items() if k not in ("vision", "language")}
    (folder / "config.json").write_text(json.dumps(top, indent=2, sort_keys=True))


def write_tiny_vlm(folder: Path) -> None:
    """Build vlm-tiny with its fixed seed and save it to `folder`."""
    from transformers import Qwen3Model, SiglipVisionModel

    config = json.loads(json.dumps(VLM_TINY))
    tokenizer = build_word_tokenizer(config["num_views"])
    config["language"]["vocab_size"] = len(tokenizer)
    config["language"]["pad_token_id"] = tokenizer.pad_token_id
    vision_cfg, language_cfg = _sub_configs(config)
    with seeded(VLM_SEED):
        backbone = EagleBackbone(
            SiglipVisionModel(vision_cfg),
            Qwen3Model(language_cfg),
            tokenizer.convert_tokens_to_ids(IMG_CONTEXT),
        )
    save_vlm(backbone, tokenizer, config, folder)


def _folder_config(folder: Path) -> dict[str, Any]:
    config = read_config(folder)
    if config["model_type"] != MODEL_TYPE:
        raise UserError(
            f"{folder / 'config.json'}: model_type {config['model_type']!r} is not {MODEL_TYPE!r}"
        )
    for sub, key in (("vision_model", "vision"), ("language_model", "language")):
        config[key] = read_config(folder / sub)
    return config


def resolve_vlm_folder(name: str, checkpoint: str | Path | None, home: str | Path | None) -> tuple[Path, str]:
    from pvi_pipeline.encoders.presets import Preset

    if name == "vlm-tiny":
        recipe = Preset(
            "vlm-tiny", VLM_TINY, tiny=True, seed=VLM_SEED, extra={"words": TINY_WORDS}
        ).recipe_hash
        return materialize(name, recipe, write_tiny_vlm, home), name
    if name == "vlm-groot-n1.5":
        return checkpoint_dir(Preset(name, VLM_GROOT_N15, tiny=False, hf_repo=VLM_HF_REPO), checkpoint), name
    if Path(name).is_dir():
        return Path(name), ""
    from pvi_pipeline.encoders.names import did_you_mean

    raise UserError(
        f"VLM {name!r}: not a preset ({', '.join(VLM_PRESETS)}) and not a local folder"
        f"{did_you_mean(name, VLM_PRESETS)}"
    )


def _folder_spec(
    folder: Path, preset: str, config: dict[str, Any], *, out_dtype: str, num_params: int
) -> VLMSpec:
    """The full spec of the VLM in `folder`, identity included (`config` from `_folder_config`).

    The one place the VLM identity is computed: `load_vlm` and `vlm_checkpoint_spec` both call
    it, so a spec read without building the model always equals the loaded VLM's.
    """
    config["language"]["num_hidden_layers"] = int(config["select_layer"])  # the layers that run
    tokenizer_bytes = (folder / "tokenizer" / "tokenizer.json").read_bytes()
    identity = identity_hash(
        MODEL_TYPE,
        config,
        weights_digest(folder),
        _preprocessing(config),
        tokenizer_sha256=hashlib.sha256(tokenizer_bytes).hexdigest(),
    )
    return _make_spec(
        config,
        preset=preset,
        checkpoint=str(folder.resolve()),
        identity=identity,
        out_dtype=out_dtype,
        num_params=num_params,
    )


def load_vlm(
    name: str,
    *,
    checkpoint: str | Path | None = None,
    device: str | torch.device = "cpu",
    dtype: torch.dtype | None = None,
    home: str | Path | None = None,
) -> VLMEncoder:
    """A frozen VLM in eval mode: "vlm-tiny", "vlm-groot-n1.5" (with checkpoint=) or a local folder
    in the format of the module docstring."""
    from safetensors.torch import load_file
    from transformers import AutoTokenizer, Qwen3Config, Qwen3Model, SiglipVisionModel

    folder, preset = resolve_vlm_folder(name, checkpoint, home)
    config = _folder_config(folder)
    device = torch.device(device)
    tiny = preset == "vlm-tiny"
    dtype = dtype or (torch.bfloat16 if device.type == "cuda" and not tiny else torch.float32)
    select_layer = int(config["select_layer"])
    with quiet_transformers():
        tokenizer = AutoTokenizer.from_pretrained(folder / "tokenizer")
        vision, vision_info = SiglipVisionModel.from_pretrained(
            folder / "vision_model", dtype=dtype, output_loading_info=True
        )
        # Keep the first select_layer decoder layers (the rest of a full LLM is never loaded).
        language_cfg = Qwen3Config.from_pretrained(folder / "language_model")
        if language_cfg.num_hidden_layers < select_layer:
            raise UserError(
                f"{folder / 'language_model' / 'config.json'}: {language_cfg.num_hidden_layers} layers, "
                f"fewer than select_layer={select_layer}"
            )
        language_cfg.num_hidden_layers = select_layer
        if language_cfg.layer_types is not None:
            language_cfg.layer_types = language_cfg.layer_types[:select_layer]
        language, language_info = Qwen3Model.from_pretrained(
            folder / "language_model", config=language_cfg, dtype=dtype, output_loading_info=True
        )
    for sub, info in (("vision_model", vision_info), ("language_model", language_info)):
        if info["missing_keys"]:
            raise UserError(f"{folder / sub}: weights missing for {sorted(info['missing_keys'])[:5]}")
    img_context_id = tokenizer.convert_tokens_to_ids(IMG_CONTEXT)
    backbone = EagleBackbone(vision, language, img_context_id)
    backbone.mlp1.load_state_dict(load_file(folder / "mlp1.safetensors"))
    backbone = backbone.to(device=device, dtype=dtype)
    spec = _folder_spec(
        folder,
        preset,
        config,
        out_dtype=str(dtype).removeprefix("torch."),
        num_params=sum(p.numel() for p in backbone.parameters()),
    )
    return VLMEncoder(backbone, tokenizer, spec)


def _meta_num_params(config: dict[str, Any]) -> int:
    """Parameters of the backbone that runs (select_layer decoder layers), built on the meta device."""
    from transformers import Qwen3Model, SiglipVisionModel

    vision_cfg, language_cfg = _sub_configs(config, int(config["select_layer"]))
    with torch.device("meta"):
        meta = EagleBackbone(SiglipVisionModel(vision_cfg), Qwen3Model(language_cfg), img_context_id=0)
    return sum(p.numel() for p in meta.parameters())


def vlm_spec_from_preset(name: str, dtype: str | None = None) -> VLMSpec:
    """VLM spec from the config alone (meta device parameter count, identity "")."""
    if name in VLM_PRESETS:
        config, tiny = json.loads(json.dumps(VLM_PRESETS[name][0])), VLM_PRESETS[name][1]
        if tiny:
            config["language"]["vocab_size"] = len(build_word_tokenizer(config["num_views"]))
    else:
        config, tiny = _folder_config(Path(name)), False
    num_params = _meta_num_params(config)
    config["language"]["num_hidden_layers"] = int(config["select_layer"])
    return _make_spec(
        config,
        preset=name if name in VLM_PRESETS else "",
        checkpoint="",
        identity="",
        out_dtype=dtype or ("float32" if tiny else "bfloat16"),
        num_params=num_params,
    )


def vlm_checkpoint_spec(
    name: str,
    *,
    checkpoint: str | Path | None = None,
    dtype: str | None = None,
    home: str | Path | None = None,
) -> VLMSpec:
    """The full VLM spec, identity included, without building the model: equals
    `load_vlm(name, checkpoint=..., home=...).spec` (dtype by name; default as `vlm_spec_from_preset`).
    vlm-tiny is written to disk first, as `load_vlm` would."""
    folder, preset = resolve_vlm_folder(name, checkpoint, home)
    config = _folder_config(folder)
    num_params = _meta_num_params(config)
    out_dtype = dtype or ("float32" if preset == "vlm-tiny" else "bfloat16")
    return _folder_spec(folder, preset, config, out_dtype=out_dtype, num_params=num_params)


def convert_groot_backbone(
    checkpoint: str | Path,
    tokenizer: str | Path,
    out: str | Path,
    config: dict[str, Any] | None = None,
) -> Path:
    """Write a VLM folder (module docstring format) from a GR00T N1.5 checkpoint's backbone.

    checkpoint: folder with the N1.5 `*.safetensors` (keys `backbone.eagle_model.*`, docs/reference/groot_n15_action_head.md §5.2)
    tokenizer:  folder with the Eagle 2.5 tokenizer (must know `<IMG_CONTEXT>`)
    config:     sizes, default the N1.5 ones (`VLM_GROOT_N15`)
    Tensors are regrouped without building the model: decoder layers past `select_layer` are
    dropped, and a checkpoint that stores only the tied `lm_head.weight` gets it as
    `embed_tokens.weight` (docs/reference/groot_n15_action_head.md §5.3). `load_vlm(out)` then checks every key.
    """
    from safetensors import safe_open
    from safetensors.torch import save_file
    from transformers import AutoTokenizer

    checkpoint, out = Path(checkpoint), Path(out)
    config = json.loads(json.dumps(config or VLM_GROOT_N15))
    select_layer = int(config["select_layer"])
    parts: dict[str, dict[str, torch.Tensor]] = {
        "vision_model.": {},
        "language_model.model.": {},
        "mlp1.": {},
    }
    lm_head = None
    for path in sorted(checkpoint.glob("*.safetensors")):
        with safe_open(str(path), "pt") as f:
            for key in f.keys():
                if not key.startswith("backbone.eagle_model."):
                    continue
                name = key.removeprefix("backbone.eagle_model.")
                if name == "language_model.lm_head.weight":
                    lm_head = f.get_tensor(key)
                    continue
                part = next((p for p in parts if name.startswith(p)), None)
                if part is None:
                    raise UserError(f"{path}: tensor {key!r} is not part of the Eagle backbone layout")
                sub = name.removeprefix(part)
                if sub.startswith("layers.") and int(sub.split(".")[1]) >= select_layer:
                    continue  # past select_layer: never runs
                parts[part][sub] = f.get_tensor(key)
    if not any(parts.values()):
        raise UserError(
            f"{checkpoint}: no 'backbone.eagle_model.*' tensors in *.safetensors; not a GR00T N1.5 checkpoint"
        )
    if "embed_tokens.weight" not in parts["language_model.model."] and lm_head is not None:
        parts["language_model.model."]["embed_tokens.weight"] = lm_head
    with quiet_transformers():
        tok = AutoTokenizer.from_pretrained(tokenizer)
    if IMG_CONTEXT not in tok.get_vocab():
        raise UserError(f"{tokenizer}: the tokenizer has no {IMG_CONTEXT} token")
    vision_cfg, language_cfg = _sub_configs(config, select_layer)
    for part, sub_dir, cfg in (
        ("vision_model.", "vision_model", vision_cfg),
        ("language_model.model.", "language_model", language_cfg),
    ):
        (out / sub_dir).mkdir(parents=True, exist_ok=True)
        cfg.save_pretrained(out / sub_dir)
        tensors = {k: v.contiguous() for k, v in parts[part].items()}
        save_file(tensors, out / sub_dir / "model.safetensors", metadata={"format": "pt"})
    save_file({k: v.contiguous() for k, v in parts["mlp1."].items()}, out / "mlp1.safetensors")
    with quiet_transformers():
        tok.save_pretrained(out / "tokenizer")
    config["language"]["num_hidden_layers"] = select_layer
    top = {k: v for k, v in config.items() if k not in ("vision", "language")}
    (out / "config.json").write_text(json.dumps(top, indent=2, sort_keys=True))
    return out
