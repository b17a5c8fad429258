"""`CacheLoader`: an infinite, exactly resumable stream of training batches from feature caches.

Reading strategy (docs/reference/zarr_cache_bench.md §6.4):
- the small per-sample arrays (state, action chunk + mask, VLM mask, indices: ~1 KB a sample)
  of every committed unit are read once at start-up, one call per (feature, unit), and held in
  RAM, already normalized with the cache's statistics;
- the large features (encoder tokens, VLM embeddings) are read one sample per call (one chunk
  file each) by a pool of `num_workers` threads, `prefetch` batches ahead.
Every read is checked (`CacheStore.read_sample` / `read_unit`, cache/integrity.py): a missing,
truncated or undecodable chunk file, one that fails its crc32c checksum, NaN / inf / absurd
values, or index arrays that disagree with the done markers stop with a UserError naming the
cache, file, unit, episode and sample. The checks run on the reader threads: the value check is
one integer pass per sample (a tiny training step: 19.1 vs 19.0 steps/s with and without it),
the checksum 3.3 ms per 19.5 MB paper-size sample (+15 % on `read_sample`; docs/cache_format.md).

Order: the stream is a pure function of (seed, position). Global stream position `p` is drawn
from cache `c(p)` (per-block seeded choice by the mixture weights); it is the `q`-th draw from
that cache, and that cache's sample is `perm(seed, c, epoch = q // N_c)[q % N_c]`: a fresh
uniform permutation of the whole cache each epoch, so no episode is re-read to shuffle. With
`focus` = (start, end, repeat), a cache's epoch lists each sample whose frame index is in
[start, end) `repeat` times (the permutation runs over that longer list), so a short, decisive
part of every episode is drawn `repeat` times as often. Rank `r`
of `W` takes batch `k` = positions `[(k·W + r)·B, (k·W + r + 1)·B)`, so ranks are disjoint and
together cover every epoch. `state_dict()` is just the next batch index: resume is exact.

Quantized features (`extract --storage`, cache/quantize.py) are read as their int8 codes and
`<name>.scale` scales, stacked into a batch like any other, then dequantized: here on the CPU
by default, or, with `dequantize=False`, handed out as `quantize.Quantized` (codes + scales) for
the trainer to move to its device and dequantize there (`training.loop.to_device`), so only a
quarter (int8, fp8) or an eighth (int4) of the bytes cross to the GPU.

    loader = CacheLoader(["cache.zarr"], aux=["vjepa2"], batch_size=32, seed=0)
    batch = next(iter(loader))   # dict keyed by schemas.keys (B_STATE, B_ACTION, B_AUX, ...)
"""

from __future__ import annotations

import time
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from pvi_pipeline.cache.quantize import Quantized, scale_name, torch_dtype
from pvi_pipeline.cache.store import CacheStore
from pvi_pipeline.errors import UserError
from pvi_pipeline.schemas import keys
from pvi_pipeline.schemas.cache import ENV_STATE_FEATURE, VLM_FEATURE

MIX_BLOCK = 4096  # stream positions per seeded mixture draw


def to_torch(array: np.ndarray, logical_dtype: str):
    """numpy array in its stored dtype -> torch tensor of the logical dtype, without a copy
    (bf16 is stored as uint16 bits: view them as int16, then as bfloat16)."""
    import torch

    if logical_dtype == "bfloat16":
        return torch.from_numpy(array.view(np.int16)).view(torch.bfloat16)
    return torch.from_numpy(array)


def check_env_state(stores: list[CacheStore], why: str = "low-dim mode (--env-state)") -> int:
    """Width E of the caches' `environment_state` (low-dim mode). UserError when a cache has none
    or two caches of a mixture have different widths; `why` says who needs it."""
    for s in stores:
        if not s.env_state_dim:
            raise UserError(
                f"{s.path}: {why} reads the per-sample field '{ENV_STATE_FEATURE}' (the dataset's "
                f"{keys.OBS_ENV_STATE}), but this cache has none; extract it from demos that record "
                "it (pvi-pipeline demos writes it for every task with objects)"
            )
    first = stores[0]
    for s in stores[1:]:
        if s.env_state_dim != first.env_state_dim:
            raise UserError(
                f"{s.path}: '{ENV_STATE_FEATURE}' has {s.env_state_dim} dims, {first.path}'s has "
                f"{first.env_state_dim}; caches trained together in low-dim mode need the same objects"
            )
    return first.env_state_dim


def _check_storage(sources: list[_Source]) -> None:
    """Caches read into one batch must store each quantized feature the same way (a batch stacks
    their codes and scales): UserError naming the two caches otherwise."""
    first = sources[0]
    for s in sources[1:]:
        for name, spec in first.specs.items():
            other = s.specs[name]
            if (spec.quantized or other.quantized) and (spec.storage, spec.shape, spec.tensor_dtype) != (
                other.storage,
                other.shape,
                other.tensor_dtype,
            ):
                raise UserError(
                    f"{s.store.path}: '{name}' is stored as {other.storage} {other.tensor_dtype}, "
                    f"{first.store.path}'s as {spec.storage} {spec.tensor_dtype}; caches trained together "
                    "need one storage type per feature (extract them with the same --storage)"
                )


class _Source:
    """One cache: small features in RAM, lazily opened large-feature arrays."""

    def __init__(self, path: str | Path, index: int, aux: list[str], with_vlm: bool, env_state: bool = False):
        from pvi_pipeline.data.stats import normalize

        self.store = CacheStore.open(path)
        self.index = index
        if env_state:
            check_env_state([self.store])
        feats = self.store.layout.features
        missing = [a for a in aux if a not in feats or feats[a].source != "encoder"]
        if missing:
            have = sorted(n for n, f in feats.items() if f.source == "encoder" and f.storage != "scale")
            raise UserError(
                f"{path}: cache has no encoder feature {missing}; it holds {have}. "
                "Re-extract with --encoder for it, or train with --aux among those."
            )
        self.large = list(aux) + ([VLM_FEATURE] if with_vlm else [])
        manifest = self.store.manifest()
        if manifest.num_rows == 0:
            raise UserError(
                f"{path}: the cache has no committed samples (empty manifest.parquet); "
                f"run `pvi-pipeline extract` to completion or check `pvi-pipeline status {path}`"
            )
        self.size = manifest.num_rows
        unit_col = manifest.column("unit").to_pylist()
        self.units = list(dict.fromkeys(unit_col))
        unit_pos = {u: i for i, u in enumerate(self.units)}
        self.sample_unit = np.array([unit_pos[u] for u in unit_col], dtype=np.int64)
        self.sample_row = manifest.column("sample").to_numpy()

        small = ["state", "action", "action_mask", "vl_mask", "episode_index", "frame_index", "task_index"]
        if not with_vlm:
            small.remove("vl_mask")
        if env_state:
            small.append(ENV_STATE_FEATURE)
        per_unit = {u: self.store.read_unit(u, small) for u in self.units}  # checked reads
        ram = {}
        for name in small:
            full = np.concatenate([per_unit[u][name] for u in self.units])
            # manifest rows index the unit arrays: gather them in manifest order
            offsets = np.cumsum([0] + [len(per_unit[u][name]) for u in self.units])[:-1]
            ram[name] = full[offsets[self.sample_unit] + self.sample_row]
        self._check_indices(ram, manifest)
        ram["state"] = normalize(ram["state"], self.store.stats["state"]).astype(np.float32)
        ram["action"] = normalize(ram["action"], self.store.stats["action"]).astype(np.float32)
        if env_state:  # the same min-max convention as state, with the cache's own stats
            stats = self.store.stats[ENV_STATE_FEATURE]
            ram[ENV_STATE_FEATURE] = normalize(ram[ENV_STATE_FEATURE], stats).astype(np.float32)
        self.ram = ram
        self.logical = {n: feats[n].logical_dtype for n in self.large}
        self.specs = {n: feats[n] for n in self.large}
        # what each sample read gives: the large features, and the scales of quantized ones
        self.reads = [r for n in self.large for r in [n, *[scale_name(n)] * feats[n].quantized]]
        self._arrays: dict[tuple[str, int], Any] = {}
        self.set_focus(None)

    def set_focus(self, focus: tuple[int, int, int] | None) -> None:
        """order: the sample index of each draw of an epoch (None: each sample once)."""
        self.order, self.draws = None, self.size
        if focus is None:
            return
        start, end, repeat = focus
        if not (0 <= start < end and repeat >= 1):
            raise UserError(f"focus {focus}: need 0 <= start < end and repeat >= 1")
        frames = self.ram["frame_index"]
        hit = (frames >= start) & (frames < end)
        if not hit.any():
            raise UserError(
                f"{self.store.path}: no sample is anchored at frames [{start}, {end}) (the cache's "
                f"anchors run {int(frames.min())}..{int(frames.max())}); pick a range inside them"
            )
        self.order = np.repeat(np.arange(self.size), np.where(hit, repeat, 1))
        self.draws = len(self.order)

    def _check_indices(self, ram: dict[str, np.ndarray], manifest) -> None:
        """The index arrays must say what the done markers (the manifest) say: a damaged shard
        file that still decodes shows up here before it feeds training a wrong episode or frame."""
        for name in ("episode_index", "frame_index", "task_index"):
            wrong = np.flatnonzero(ram[name] != manifest.column(name).to_numpy())
            if len(wrong):
                i = int(wrong[0])
                unit, row = self.units[self.sample_unit[i]], int(self.sample_row[i])
                said = manifest.column(name)[i].as_py()
                raise self.store.corrupt(
                    unit,
                    (row, row + 1),
                    self.store.path / name / f"ep_{unit}",
                    f"says {name} {int(ram[name][i])}, the unit's done marker says {said}",
                )

    def read_large(self, i: int) -> dict[str, np.ndarray]:
        """Large features of sample i (one chunk file per feature), stored dtypes. Checked: a
        missing, truncated or undecodable chunk file, or NaN / inf / absurd values in it, is a
        UserError naming the cache, file, unit, episode and sample (CacheStore.read_sample)."""
        unit, row = int(self.sample_unit[i]), int(self.sample_row[i])
        out = {}
        for name in self.reads:  # a quantized feature: its codes, then its scales
            arr = self._arrays.get((name, unit))
            if arr is None:
                arr = self._arrays.setdefault((name, unit), self.store.open_array(name, self.units[unit]))
            out[name] = self.store.read_sample(name, self.units[unit], row, arr)
        return out


class CacheLoader:
    """Batches from one or several caches (a multi-task mixture).

    paths:      cache stores; `weights` gives each one's share of the samples (default: by size)
    aux:        encoder feature names to read into batch[B_AUX] (may be empty)
    with_vlm:   also read VLM embeddings + mask (B_VL_EMBS, B_VL_MASK)
    rank, world_size: data-parallel sharding (disjoint batches per rank)
    num_workers: reader threads for the per-sample large-feature reads; prefetch: batches ahead
    embodiment_id: value of batch[B_EMBODIMENT] (one robot per cache set)
    env_state:  low-dim mode: also yield B_ENV_STATE (every cache must hold environment_state,
                all of the same width)
    focus:      (start, end, repeat): draw the samples anchored at frames [start, end) `repeat`
                times as often (e.g. the steps where a memory task's decision is made)
    dequantize: quantized features (extract --storage) dequantized on the CPU here (True), or
                handed out as `quantize.Quantized` for the caller to move and dequantize (False)

    Batch (torch tensors): state [B, S] f32, action [B, H, A] f32 (both normalized to [-1, 1]),
    with env_state environment_state [B, E] f32 (normalized the same way),
    action_mask [B, H] bool, vl_embs [B, S_vl, D], vl_mask [B, S_vl] bool,
    aux {name: [B, N, d_E]} (bf16 caches give bf16 tensors; quantized ones their encoder's dtype,
    or Quantized with dequantize=False), embodiment_id / task_index /
    episode_index / frame_index [B] long.
    """

    def __init__(
        self,
        paths: list[str | Path] | str | Path,
        aux: list[str] | tuple[str, ...] = ("vjepa2",),
        batch_size: int = 32,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        weights: list[float] | None = None,
        *,
        with_vlm: bool = True,
        num_workers: int = 2,
        prefetch: int = 2,
        embodiment_id: int = 0,
        env_state: bool = False,
        focus: tuple[int, int, int] | None = None,
        dequantize: bool = True,
    ):
        if isinstance(paths, (str, Path)):
            paths = [paths]
        if not paths:
            raise UserError("CacheLoader: no cache paths given")
        if not 0 <= rank < world_size:
            raise UserError(f"CacheLoader: rank {rank} is outside world_size {world_size}")
        if batch_size < 1:
            raise UserError(f"CacheLoader: batch_size must be >= 1, got {batch_size}")
        self.sources = [_Source(p, i, list(aux), with_vlm, env_state) for i, p in enumerate(paths)]
        self.focus = None if focus is None else [int(v) for v in focus]
        for source in self.sources:
            source.set_focus(focus)
        if env_state:
            check_env_state([s.store for s in self.sources])
        _check_storage(self.sources)
        self.dequantize = dequantize
        self.aux = list(aux)
        self.with_vlm = with_vlm
        self.env_state = env_state
        self.batch_size = batch_size
        self.seed = int(seed)
        self.rank = rank
        self.world_size = world_size
        self.embodiment_id = embodiment_id
        sizes = np.array([s.size for s in self.sources], dtype=np.float64)
        w = sizes if weights is None else np.asarray(weights, dtype=np.float64)
        if w.shape != sizes.shape or (w < 0).any() or w.sum() <= 0:
            raise UserError(
                f"CacheLoader: weights {weights} must be {len(paths)} non-negative numbers, not all 0"
            )
        self.weights = w / w.sum()
        self.num_workers = max(1, num_workers)
        self.prefetch = max(0, prefetch)
        self.data_wait_s = 0.0
        self._next = 0  # next batch index of this rank
        self._block_counts: list[np.ndarray] = [np.zeros(len(self.sources), dtype=np.int64)]
        self._blocks: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._perms: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self._pool: ThreadPoolExecutor | None = None
        self._pending: dict[int, list[Future]] = {}

    # -- the order: pure functions of (seed, position) ------------------------------------------

    @property
    def num_samples(self) -> int:
        """Draws in one epoch of the mixture (the samples, focus repeats counted)."""
        return sum(s.draws for s in self.sources)

    @property
    def epoch(self) -> float:
        """Epochs of the mixture consumed by all ranks together."""
        return self._next * self.world_size * self.batch_size / self.num_samples

    def _block_choice(self, block: int) -> np.ndarray:
        if len(self.sources) == 1:
            return np.zeros(MIX_BLOCK, dtype=np.int64)
        rng = np.random.default_rng([self.seed, 0x6D6978, block])
        return rng.choice(len(self.sources), size=MIX_BLOCK, p=self.weights)

    def _block(self, block: int) -> tuple[np.ndarray, np.ndarray]:
        """(cache chosen at each position of the block, how many earlier positions of the block
        chose the same cache)."""
        hit = self._blocks.get(block)
        if hit is None:
            choice = self._block_choice(block)
            onehot = np.eye(len(self.sources), dtype=np.int64)[choice]  # [MIX_BLOCK, C]
            within = (np.cumsum(onehot, axis=0) - onehot)[np.arange(MIX_BLOCK), choice]
            hit = self._blocks[block] = (choice, within)
            while len(self._blocks) > 4:
                self._blocks.popitem(last=False)
        return hit

    def _counts_before(self, block: int) -> np.ndarray:
        while len(self._block_counts) <= block:
            b = len(self._block_counts) - 1
            add = np.bincount(self._block_choice(b), minlength=len(self.sources))
            self._block_counts.append(self._block_counts[-1] + add)
        return self._block_counts[block]

    def _perm(self, source: int, epoch: int) -> np.ndarray:
        key = (source, epoch)
        perm = self._perms.get(key)
        if perm is None:
            rng = np.random.default_rng([self.seed, source, epoch])
            src = self.sources[source]
            perm = rng.permutation(src.draws)  # without focus: draws == size, order is None
            if src.order is not None:
                perm = src.order[perm]
            self._perms[key] = perm
            while len(self._perms) > 2 * len(self.sources):
                self._perms.popitem(last=False)
        return perm

    def positions(self, batch: int) -> np.ndarray:
        """Global stream positions of this rank's `batch`-th batch."""
        start = (batch * self.world_size + self.rank) * self.batch_size
        return np.arange(start, start + self.batch_size, dtype=np.int64)

    def samples(self, batch: int) -> list[tuple[int, int]]:
        """(cache index, sample index in that cache's manifest) for this rank's batch."""
        out = []
        for p in self.positions(batch):
            block, off = divmod(int(p), MIX_BLOCK)
            choice, within = self._block(block)
            c = int(choice[off])
            q = int(self._counts_before(block)[c] + within[off])
            draws = self.sources[c].draws
            out.append((c, int(self._perm(c, q // draws)[q % draws])))
        return out

    # -- reading ----------------------------------------------------------------------------

    def _submit(self, batch: int) -> None:
        if batch in self._pending:
            return
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.num_workers, thread_name_prefix="cache-reader")
        self._pending[batch] = [
            self._pool.submit(self.sources[c].read_large, i) for c, i in self.samples(batch)
        ]

    def _assemble(self, batch: int, large: list[dict[str, np.ndarray]]) -> dict[str, Any]:
        return self._batch_of(self.samples(batch), large)

    def read_batch(self, picks: list[tuple[int, int]]) -> dict[str, Any]:
        """The batch of the given (cache index, sample index) pairs, read now (no prefetch): for
        diagnostics that feed a policy chosen samples, e.g. the same step of paired episodes."""
        return self._batch_of(picks, [self.sources[c].read_large(i) for c, i in picks])

    def _batch_of(self, picks: list[tuple[int, int]], large: list[dict[str, np.ndarray]]) -> dict[str, Any]:
        import torch

        def small(name: str) -> np.ndarray:
            return np.stack([self.sources[c].ram[name][i] for c, i in picks])

        out: dict[str, Any] = {
            keys.B_STATE: torch.from_numpy(small("state")),
            keys.B_ACTION: torch.from_numpy(small("action")),
            keys.B_ACTION_MASK: torch.from_numpy(small("action_mask")),
            keys.B_EMBODIMENT: torch.full((len(picks),), self.embodiment_id, dtype=torch.long),
            keys.B_TASK_INDEX: torch.from_numpy(small("task_index").astype(np.int64)),
            keys.B_EPISODE_INDEX: torch.from_numpy(small("episode_index").astype(np.int64)),
            keys.B_FRAME_INDEX: torch.from_numpy(small("frame_index").astype(np.int64)),
        }
        logical, specs = self.sources[0].logical, self.sources[0].specs
        for name in self.large_features:
            stacked = np.stack([s[name] for s in large])
            spec = specs[name]
            if spec.quantized:  # codes + scales stacked, then dequantized (here, or on the device)
                scales = torch.from_numpy(np.stack([s[scale_name(name)] for s in large]))
                q = Quantized(torch.from_numpy(stacked), scales, spec.storage, torch_dtype(spec.tensor_dtype))
                tensor = q.dequantize() if self.dequantize else q
            else:
                tensor = to_torch(stacked, logical[name])
            if name == VLM_FEATURE:
                out[keys.B_VL_EMBS] = tensor
            else:
                out.setdefault(keys.B_AUX, {})[name] = tensor
        out.setdefault(keys.B_AUX, {})
        if self.with_vlm:
            out[keys.B_VL_MASK] = torch.from_numpy(small("vl_mask"))
        if self.env_state:
            out[keys.B_ENV_STATE] = torch.from_numpy(small(ENV_STATE_FEATURE))
        return out

    @property
    def large_features(self) -> list[str]:
        return self.sources[0].large

    def __iter__(self):
        return self

    def __next__(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        k = self._next
        for b in range(k, k + self.prefetch + 1):
            self._submit(b)
        large = [f.result() for f in self._pending.pop(k)]
        batch = self._assemble(k, large)
        self._next = k + 1
        self.data_wait_s += time.perf_counter() - t0
        return batch

    def state_dict(self) -> dict[str, Any]:
        return {
            "next_batch": self._next,
            "seed": self.seed,
            "rank": self.rank,
            "world_size": self.world_size,
            "batch_size": self.batch_size,
            "fingerprints": [s.store.fingerprint for s in self.sources],
            "weights": self.weights.tolist(),
            "focus": self.focus,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        mine = self.state_dict()
        for key in ("seed", "world_size", "batch_size", "fingerprints", "focus"):
            if state.get(key) != mine[key]:  # (states saved before `focus` existed have none)
                raise UserError(
                    f"CacheLoader.load_state_dict: {key} was {state[key]!r}, this loader has {mine[key]!r}; "
                    "resume with the same caches and settings"
                )
        if not np.allclose(state["weights"], mine["weights"]):
            raise UserError(
                f"CacheLoader.load_state_dict: mixture weights were {state['weights']}, now {mine['weights']}"
            )
        for futures in self._pending.values():
            for f in futures:
                f.cancel()
        self._pending.clear()
        self._next = int(state["next_batch"])

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
        self._pending.clear()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
