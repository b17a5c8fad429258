"""Quantized storage of the large cache features (encoder tokens, VLM embeddings).

A feature `X` of per-sample shape [N, D] (N tokens of D channels) stored with a quantized
storage type is two arrays of the store, both large (sharded and checksummed like the others,
read with `CacheStore.read_sample`):

    X         int8 codes, [N, D] (int4: [N, D/2], two codes per byte)
    X.scale   float16 scales, [N, D/G]: one per token (G = D) or per token and group of G
              consecutive channels (channel c is in group c // G)

Storage types (`FeatureSpec.storage`; bytes per value without the scales; error bound with s the
scale of the value's token / group, as stored):

    plain       the encoder's dtype (float32 4 B, bf16 / fp16 2 B), as every store before
    int8        1 B    symmetric, one scale per token: s = max|x_token| / 127 (rounded up to
                       float16), code round(x / s) in [-127, 127];  |x - x̂| <= s / 2
    int8-g<G>   1 B    the same per token and group of G channels
    fp8-e4m3    1 B    x / s as float8 e4m3fn (torch.float8_e4m3fn, round to nearest even),
                       s = max|x_token| / 448;  |x - x̂| <= max(|x| / 16, s / 1024)
                       (3 mantissa bits: half an ulp is 1/16 of the value; below 2^-6 s the
                       subnormal step 2^-9 s)
    int4-g<G>   0.5 B  symmetric [-7, 7], one scale per token and group of G channels (default
                       G = 32): s = max|x_group| / 7;  |x - x̂| <= s / 2. Two codes per byte:
                       channel 2k in the low nibble, channel 2k + 1 in the high nibble (two's
                       complement nibbles)

x̂ is the dequantized value in float32; the loader then rounds it to the feature's
`decoded_dtype` (the encoder's output dtype, e.g. bf16: another half ulp, |x̂| / 256).

Scales are float16 (2 B each: for int4 with groups of 32 that is 1/8 of a byte per value, float32
would be 1/4) and rounded *up* to the next float16, so |x| / s never exceeds the code range and
the bound above holds for the stored scale (float16's 11-bit significand makes s at most
1/1024 above max|x| / q_max). A token of zeros has scale 0 and codes 0. Scales above float16's
65504 (max|x| > 8.3e6 for int8, 4.6e5 for int4, 2.9e7 for fp8) are refused when writing: no encoder
gives such values.

The codes of every type are stored as numpy int8 (fp8: its bits; int4: the packed byte): the
store's fill value for int8 arrays is -1 = 0xFF, which is float8 e4m3fn's NaN pattern.

Write side (numpy, on the extraction I/O thread): `quantize(x, storage)` -> (codes, scales).
Read side (torch, after the loader has stacked a batch): `dequantize(codes, scales, storage,
dtype)`; `Quantized` holds a batch's codes and scales and is moved to the training device
before it is dequantized there (`training.loop.to_device`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from pvi_pipeline.errors import UserError
from pvi_pipeline.schemas.cache import PLAIN_STORAGE, SCALE_STORAGE, FeatureSpec

SCALE_SUFFIX = ".scale"
SCALE_DTYPE = "float16"
DEFAULT_INT4_GROUP = 32
FP8_MAX = 448.0  # float8 e4m3fn's largest finite value
_FLOAT16_MAX = 65504.0

_ALIASES = {"fp8": "fp8-e4m3", "float8": "fp8-e4m3", "fp8-e4m3": "fp8-e4m3", "float8_e4m3fn": "fp8-e4m3"}
_NATIVE = {"native", PLAIN_STORAGE}
_PATTERN = re.compile(r"^(int8|int4)(?:-g(\d+))?$")


@dataclass(frozen=True)
class Scheme:
    """A storage type as numbers: kind ("int8", "fp8", "int4"), group G (0: the whole token)."""

    kind: str
    group: int

    @property
    def qmax(self) -> float:
        return {"int8": 127.0, "int4": 7.0, "fp8": FP8_MAX}[self.kind]


def canonical_storage(text: str) -> str:
    """The storage type a user wrote (native / plain, int8, int8-g64, fp8, int4, int4-g16, ...)
    as FeatureSpec.storage spells it ("plain", "int8", "int8-g64", "fp8-e4m3", "int4-g32");
    UserError for anything else."""
    t = text.strip().lower()
    if t in _NATIVE:
        return PLAIN_STORAGE
    if t in _ALIASES:
        return _ALIASES[t]
    m = _PATTERN.match(t)
    if m and (m.group(2) is None or int(m.group(2)) >= 1):
        kind, group = m.group(1), m.group(2)
        if kind == "int4":
            return f"int4-g{int(group) if group else DEFAULT_INT4_GROUP}"
        return "int8" if group is None else f"int8-g{int(group)}"
    raise UserError(
        f"--storage: unknown storage type {text!r}; use one of native, int8, int8-g<G>, fp8, int4, "
        "int4-g<G> (G: channels per scale)"
    )


def scheme(storage: str) -> Scheme:
    """The Scheme of a quantized FeatureSpec.storage ("int8", "int8-g64", "fp8-e4m3", "int4-g32")."""
    if storage == "fp8-e4m3":
        return Scheme("fp8", 0)
    m = _PATTERN.match(storage)
    if not m:
        raise ValueError(f"storage {storage!r} is not a quantized storage type")
    return Scheme(m.group(1), int(m.group(2) or 0))


def parse_storage_option(text: str | None) -> dict[str, str]:
    """`extract --storage` -> {feature name or "*" (every large feature): canonical storage}.

    "int8" -> {"*": "int8"}; "vjepa2=int4,vl_embs=int8" -> per feature; both may be mixed
    ("int8,vjepa2=int4": vjepa2 int4, every other large feature int8). Empty / None: {}."""
    out: dict[str, str] = {}
    for item in (text or "").split(","):
        item = item.strip()
        if not item:
            continue
        name, sep, value = item.rpartition("=")
        key = name.strip() if sep else "*"
        if sep and not key:
            raise UserError(f"--storage: {item!r} names no feature (use FEATURE=TYPE, e.g. vjepa2=int4)")
        if key in out:
            raise UserError(f"--storage: {key if key != '*' else 'the default'} is given twice")
        out[key] = canonical_storage(value)
    return out


def scale_name(name: str) -> str:
    return name + SCALE_SUFFIX


def quantized_specs(spec: FeatureSpec, storage: str) -> dict[str, FeatureSpec]:
    """The FeatureSpecs that store `spec` (a plain large feature [N, D]) with `storage`: {name:
    spec} for "plain", else {X: int8 codes, X.scale: float16 scales}. UserError when D does not
    split into groups of G (or into pairs, for int4)."""
    if storage == PLAIN_STORAGE:
        return {spec.name: spec}
    if not spec.large or spec.storage != PLAIN_STORAGE or len(spec.shape) < 1:
        raise UserError(f"--storage: {spec.name} is not a large feature of tokens; only those are quantized")
    s = scheme(storage)
    *lead, width = spec.shape
    group = s.group or width
    if width % group or (s.kind == "int4" and group % 2):
        raise UserError(
            f"--storage {spec.name}={storage}: {spec.name} has {width} channels, which do not split into "
            f"groups of {group}{' (int4 needs an even group)' if s.kind == 'int4' else ''}; pick a G that divides {width}"
        )
    codes_shape = [*lead, width // 2 if s.kind == "int4" else width]
    common = {"large": True, "source": spec.source}
    return {
        spec.name: FeatureSpec(
            name=spec.name,
            shape=codes_shape,
            dtype="int8",
            logical_dtype="int8",
            storage=storage,
            decoded_dtype=spec.logical_dtype,
            **common,
        ),
        scale_name(spec.name): FeatureSpec(
            name=scale_name(spec.name),
            shape=[*lead, width // group],
            dtype=SCALE_DTYPE,
            logical_dtype=SCALE_DTYPE,
            storage=SCALE_STORAGE,
            **common,
        ),
    }


def apply_storage(features: dict[str, FeatureSpec], choice: dict[str, str]) -> dict[str, FeatureSpec]:
    """The layout's features with the `--storage` choice applied (`parse_storage_option`): each
    quantized feature followed by its scales array; the order of the others kept. UserError
    for a name that is not a large feature."""
    large = [n for n, f in features.items() if f.large]
    unknown = sorted(set(choice) - {"*"} - set(large))
    if unknown:
        raise UserError(
            f"--storage: {unknown} {'is' if len(unknown) == 1 else 'are'} not large features of this cache; its large features are {large}"
        )
    out: dict[str, FeatureSpec] = {}
    for name, spec in features.items():
        storage = choice.get(name, choice.get("*", PLAIN_STORAGE)) if spec.large else PLAIN_STORAGE
        out |= quantized_specs(spec, storage)
    return out


# -- write side (numpy) ---------------------------------------------------------------------------


def to_float32(block: np.ndarray, logical_dtype: str) -> np.ndarray:
    """Values of a block in its stored dtype (bf16 as uint16 bits) as float32."""
    if logical_dtype == "bfloat16":
        return (np.ascontiguousarray(block).view(np.uint16).astype(np.uint32) << 16).view(np.float32)
    return np.asarray(block, dtype=np.float32)


def _round_up_float16(s: np.ndarray) -> np.ndarray:
    """float32 scales -> the smallest float16 >= each (so |x| / s stays within the code range)."""
    with np.errstate(over="ignore"):  # an overflow is refused below, with the values
        s16 = s.astype(np.float16)
    low = s16.astype(np.float32) < s
    if low.any():
        s16[low] = np.nextafter(s16[low], np.float16(np.inf))
    if not np.isfinite(s16).all():
        raise ValueError(
            f"values up to {float(s.max()):.3g} times the code range: a float16 scale holds at most {_FLOAT16_MAX:g}"
        )
    return s16


def quantize(x: np.ndarray, storage: str) -> tuple[np.ndarray, np.ndarray]:
    """float values [..., D] -> (codes int8 [..., D] (int4: [..., D/2]), scales float16 [..., D/G])."""
    s = scheme(storage)
    x = np.asarray(x, dtype=np.float32)
    width = x.shape[-1]
    group = s.group or width
    g = x.reshape(*x.shape[:-1], width // group, group)
    amax = np.abs(g).max(axis=-1)
    scales = _round_up_float16(amax / np.float32(s.qmax))
    s32 = scales.astype(np.float32)
    inv = np.divide(np.float32(1), s32, out=np.zeros_like(s32), where=s32 > 0)[..., None]
    y = g * inv
    if s.kind == "fp8":
        import torch

        np.clip(y, -FP8_MAX, FP8_MAX, out=y)
        codes = torch.from_numpy(y).to(torch.float8_e4m3fn).view(torch.int8).numpy()
    else:
        q = np.rint(y, out=y)
        np.clip(q, -s.qmax, s.qmax, out=q)
        codes = q.astype(np.int8)
    codes = codes.reshape(x.shape)
    if s.kind == "int4":
        low, high = codes[..., 0::2], codes[..., 1::2]
        codes = ((low & 0x0F) | (high << 4)).astype(np.int8)  # int8 << 4 wraps: the high nibble
    return codes, scales


def quantize_block(
    specs: dict[str, FeatureSpec], name: str, block: np.ndarray, logical_dtype: str
) -> dict[str, np.ndarray]:
    """One written block of feature `name` (stored dtype of the encoder, e.g. bf16 bits) in the
    store's storage: {name: block} for plain features, else {name: codes, name.scale: scales}."""
    spec = specs[name]
    if not spec.quantized:
        return {name: block}
    codes, scales = quantize(to_float32(block, logical_dtype), spec.storage)
    return {name: codes, scale_name(name): scales}


def encode_arrays(specs: dict[str, FeatureSpec], arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A unit's arrays with plain large features (in the encoder's stored dtype, as
    `extract_episode_features` gives them) turned into the store's quantized features."""
    out = {}
    for name, values in arrays.items():
        spec = specs.get(name)
        if spec is not None and spec.quantized:
            out |= quantize_block(specs, name, values, spec.decoded_dtype or "float32")
        else:
            out[name] = values
    return out


def error_bound(x: np.ndarray, scales: np.ndarray, storage: str) -> np.ndarray:
    """The stated bound of |x - dequantize(quantize(x))| per value (float32 dequantization)."""
    s = scheme(storage)
    x = np.asarray(x, dtype=np.float32)
    group = s.group or x.shape[-1]
    per = np.repeat(scales.astype(np.float32), group, axis=-1)
    if s.kind == "fp8":
        return np.maximum(np.abs(x) / 16, per / 1024)
    return per / 2


# -- read side (torch) ----------------------------------------------------------------------------


def dequantize(codes: Any, scales: Any, storage: str, dtype: Any = None) -> Any:
    """torch: codes int8 [..., D] (int4: [..., D/2]) and scales [..., D/G] -> values [..., D]
    in `dtype` (default float32), computed in float32 on the tensors' device."""
    import torch

    s = scheme(storage)
    if s.kind == "int4":
        low = (codes << 4) >> 4  # sign-extend the low nibble (int8 arithmetic shift)
        high = codes >> 4
        values = torch.stack((low, high), dim=-1).flatten(-2).to(torch.float32)
    elif s.kind == "fp8":
        values = codes.view(torch.float8_e4m3fn).to(torch.float32)
    else:
        values = codes.to(torch.float32)
    width = values.shape[-1]
    group = s.group or width
    values = values.unflatten(-1, (width // group, group)).mul_(scales.to(torch.float32).unsqueeze(-1))
    values = values.flatten(-2)
    return values if dtype is None or dtype == torch.float32 else values.to(dtype)


def torch_dtype(name: str) -> Any:
    import torch

    return getattr(torch, name)


@dataclass
class Quantized:
    """A batch of one quantized feature as the loader hands it out with `dequantize=False`:
    codes and scales (torch tensors, stacked over the batch), its storage type and the dtype it
    dequantizes to. `to(device)` moves both; `dequantize()` gives the values (on their device)."""

    codes: Any
    scales: Any
    storage: str
    dtype: Any  # torch dtype

    @property
    def shape(self) -> tuple[int, ...]:
        width = self.codes.shape[-1] * (2 if self.storage.startswith("int4") else 1)
        return (*self.codes.shape[:-1], width)

    def to(self, device: Any, non_blocking: bool = False) -> Quantized:
        return Quantized(
            self.codes.to(device, non_blocking=non_blocking),
            self.scales.to(device, non_blocking=non_blocking),
            self.storage,
            self.dtype,
        )

    def dequantize(self) -> Any:
        return dequantize(self.codes, self.scales, self.storage, self.dtype)


def roundtrip(values: Any, storage: str) -> Any:
    """torch values [..., D] -> what a cache of `storage` gives back for them (quantized, then
    dequantized, in their dtype): for features computed online that must match cached ones."""
    import torch

    if storage == PLAIN_STORAGE:
        return values
    codes, scales = quantize(values.detach().to("cpu", torch.float32).numpy(), storage)
    out = dequantize(torch.from_numpy(codes), torch.from_numpy(scales), storage, values.dtype)
    return out.to(values.device)
