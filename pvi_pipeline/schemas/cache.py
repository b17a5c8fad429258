"""The feature cache's layout as data: what the store holds, and the fingerprint that names it.

A `CacheLayout` is written into the root attributes of `cache.zarr/` by the coordinator, once,
before any worker starts; workers and readers only read it. The fingerprint hashes everything
that decides the bytes of a sample (datasets, encoder and VLM specs, window spec, anchor stride,
shrink options, stored dtypes, storage types and codecs), so a re-run with other settings is refused instead of
mixing two kinds of sample in one store. See `docs/cache_format.md`.
"""

from __future__ import annotations

import hashlib
import json
import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

# Bump when the on-disk layout changes in a way old readers cannot read.
SCHEMA_VERSION = 1

# Checksum of each large-feature chunk file: "crc32c" (zarr v3's crc32c codec, the last codec of
# the chain) for new stores; "none" for stores made before checksums, whose root attributes have
# no "checksum" key. Both read with this version: the codec chain of each array says which it is.
Checksum = Literal["none", "crc32c"]
NEW_STORE_CHECKSUM: Checksum = "crc32c"

# Large features: samples per shard file (zarr v3's sharding codec; one file holds that many
# samples of one unit, read one sample at a time through the shard index). 0: one chunk file per
# sample, the layout of stores made before shards (their root attributes have no "shard_samples").
# 1024: a whole episode of up to 1024 anchors in one file; the shard size does not change read or
# write rates (bench/bench_cache_layout.py: 16 to 1024 samples per shard within run-to-run noise,
# docs/cache_format.md), so the largest that keeps a shard to one episode at paper lengths.
NEW_STORE_SHARD_SAMPLES = 1024

# FeatureSpec.storage of a feature stored as its values (every store made before quantized
# storage; left out of the fingerprint) and of the scales array of a quantized feature.
PLAIN_STORAGE = "plain"
SCALE_STORAGE = "scale"


# Names of the small per-sample arrays every store has (besides encoder and VLM features).
SMALL_FEATURES = (
    "state",
    "action",
    "action_mask",
    "vl_mask",
    "episode_index",
    "frame_index",
    "task_index",
)
VLM_FEATURE = "vl_embs"
# Optional small array: the dataset's `observation.environment_state` [E] at the anchor frame
# (low-dim mode). Only stores of datasets that have it hold it (an older store simply has none).
ENV_STATE_FEATURE = "environment_state"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class FeatureSpec(_Strict):
    """One per-sample array: stored as `<name>/ep_<unit>` with shape `[num_samples, *shape]`."""

    name: str
    shape: list[int] = Field(description="per-sample shape (without the sample axis)")
    dtype: str = Field(description="numpy dtype stored in zarr, e.g. 'uint16' for bf16 bits")
    logical_dtype: str = Field(description="dtype the reader hands out, e.g. 'bfloat16'")
    large: bool = Field(description="True: one chunk file per sample; False: one shard per episode")
    source: Literal["encoder", "vlm", "data"] = "data"
    # How the values are stored (cache/quantize.py): "plain" (the values in `dtype`, what every
    # store made before quantized storage holds), "int8" (one scale per token), "int8-g<G>",
    # "fp8-e4m3", "int4-g<G>" (per token and group of G channels; int4 packs two values in a
    # byte, so `shape` is [N, D/2]), and "scale" for the scales array `<X>.scale` of a quantized
    # feature X. Quantized features have dtype and logical_dtype "int8" (read_sample hands out
    # the codes), and `decoded_dtype` the dtype the loader dequantizes them to.
    storage: str = Field(PLAIN_STORAGE, description="plain, int8[-g<G>], fp8-e4m3, int4-g<G>, scale")
    decoded_dtype: str | None = Field(None, description="quantized: the dtype the loader hands out")

    @property
    def bytes_per_sample(self) -> int:
        n = 1
        for d in self.shape:
            n *= d
        return n * _ITEMSIZE[self.logical_dtype]

    @property
    def quantized(self) -> bool:
        """True for a feature stored as codes plus a `<name>.scale` array."""
        return self.storage not in (PLAIN_STORAGE, SCALE_STORAGE)

    @property
    def tensor_shape(self) -> list[int]:
        """Per-sample shape of what the loader hands out (int4: two channels per stored byte)."""
        if self.storage.startswith("int4"):
            return [*self.shape[:-1], 2 * self.shape[-1]]
        return list(self.shape)

    @property
    def tensor_bytes_per_sample(self) -> int:
        """Bytes of what the loader hands out per sample (a quantized feature dequantized)."""
        return math.prod(self.tensor_shape) * _ITEMSIZE[self.tensor_dtype]

    @property
    def tensor_dtype(self) -> str:
        """The dtype the loader hands out (a quantized feature's dequantized dtype)."""
        return self.decoded_dtype or self.logical_dtype


_ITEMSIZE = {
    "bfloat16": 2,
    "float16": 2,
    "float32": 4,
    "float64": 8,
    "bool": 1,
    "int64": 8,
    "int32": 4,
    "uint16": 2,
    "uint8": 1,
    "int8": 1,
}


class DatasetRef(_Strict):
    """A source dataset as it was when the store was created."""

    root: str
    identity: str = Field(description="the data layer's content hash of the dataset")
    fps: float
    num_episodes: int
    tasks: dict[int, str] = Field(default_factory=dict)


class UnitSpec(_Strict):
    """A work unit: one episode of one dataset. `id` is unique across the store's datasets."""

    id: str
    dataset_index: int
    episode_index: int
    num_frames: int
    num_samples: int


class ShrinkOptions(_Strict):
    """Ways to make the cache smaller (their byte cost is printed by `extract --dry-run`)."""

    anchor_stride: int = Field(1, ge=1, description="one sample every K frames")
    spatial_pool: int = Field(1, ge=1, description="average-pool P×P spatial tokens of each image/tubelet")
    last_tubelet_only: bool = Field(False, description="V-JEPA2: keep only the newest tubelet's tokens")


class CacheLayout(_Strict):
    """Everything that defines the store's contents; its hash is the fingerprint."""

    schema_version: int = SCHEMA_VERSION
    datasets: list[DatasetRef]
    encoders: dict[str, dict[str, Any]] = Field(description="feature name -> encoder spec dict")
    vlm: dict[str, Any]
    window: dict[str, Any] = Field(description="WindowSpec as a dict")
    shrink: ShrinkOptions = ShrinkOptions()
    compress: bool = False
    checksum: Checksum = Field(NEW_STORE_CHECKSUM, description="checksum codec of the large features")
    shard_samples: int = Field(
        NEW_STORE_SHARD_SAMPLES, ge=0, description="large features: samples per shard file (0: a file each)"
    )
    features: dict[str, FeatureSpec]

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any]) -> CacheLayout:
        """The layout in a store's root attributes (which also hold fingerprint and stats). A store
        made before chunk checksums has no "checksum" attribute: its chunks carry none; one made
        before shards has no "shard_samples": one chunk file per sample."""
        fields = {k: v for k, v in attrs.items() if k in cls.model_fields}
        return cls.model_validate({"checksum": "none", "shard_samples": 0} | fields)

    def fingerprint(self, with_roots: bool = False) -> str:
        """sha256 (first 16 hex digits) of the canonical JSON of the layout, paths left out.

        Where things live is not what they are: the datasets are covered by their content
        `identity` (so machines that mount shared storage at different paths work on one cache),
        the encoder weights by each spec's `identity` (moving a checkpoint folder must not
        invalidate a cache). `with_roots`: the fingerprint of stores made before 2026-12, which
        included each dataset's absolute root (still accepted when such a store is reopened).
        """
        blob = json.dumps(self.identity_dict(with_roots), sort_keys=True, default=str).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def identity_dict(self, with_roots: bool = False) -> dict[str, Any]:
        """The layout as the fingerprint sees it (location fields dropped; "checksum" and
        "shard_samples" only where set, and a feature's "storage" / "decoded_dtype" only where it is
        quantized, so stores made before them keep their fingerprint)."""
        d = self.model_dump(mode="json")
        if d["checksum"] == "none":
            d.pop("checksum")
        if d["shard_samples"] == 0:
            d.pop("shard_samples")
        for spec in [*d["encoders"].values(), d["vlm"]]:
            spec.pop("checkpoint", None)
        for feature in d["features"].values():  # plain storage: the JSON of stores made before it
            if feature.get("storage") == PLAIN_STORAGE:
                feature.pop("storage")
            if feature.get("decoded_dtype") is None:
                feature.pop("decoded_dtype", None)
        if not with_roots:
            for ds in d["datasets"]:
                ds.pop("root", None)
        return d

    @property
    def bytes_per_sample(self) -> int:
        return sum(f.bytes_per_sample for f in self.features.values())
