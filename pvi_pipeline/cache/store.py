"""`CacheStore`: the Zarr v3 feature store (layout in `docs/cache_format.md`).

    cache.zarr/
      zarr.json                   root group; attributes = CacheLayout + fingerprint + stats
      <feature>/                  one group per feature (encoder names, vl_embs, state, ...)
        ep_<unit>/                one array per (feature, unit): [num_samples, *shape]
        .tmp-ep_<unit>-<uuid>/    a unit being written (renamed to ep_<unit> on commit)
      _ledger/                    units, leases, done / failed markers (see ledger.py)
      manifest.parquet            one row per committed sample, rebuilt from the done markers

Create-then-fill: `CacheStore.create` (the coordinator, once) builds the whole hierarchy in a
temporary sibling folder and renames it into place, so concurrent creators cannot interleave
(zarr's own creation is check-then-write; docs/reference/zarr_cache_bench.md §4.5). Workers only add
their own `ep_<unit>` arrays, each written in a temp folder, synced once per unit and renamed: two workers never
write the same file, and a reader never sees half a unit.

Large-feature chunks end with zarr's crc32c codec (layout "checksum": "crc32c"; stores made before
have "none"), checked on every read and by `verify_unit` (`status --verify`). They are grouped
`layout.shard_samples` to a shard file (zarr v3's sharding format, cache/shards.py); stores made
before shards have one chunk file per sample (`shard_samples` 0). A sample read reads only its
own bytes either way.
"""

from __future__ import annotations

import itertools
import os
import shutil
import socket
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from pvi_pipeline.atomic import replacing
from pvi_pipeline.cache.integrity import (
    VALUE_LIMIT,
    bad_rows,
    blosc_codec,
    chunk_codecs,
    codec_chain,
    decode_chunk,
    encode_chunk,
)
from pvi_pipeline.cache.ledger import LEDGER_DIR, Lease, Ledger, read_json
from pvi_pipeline.cache.shards import INDEX_CACHE, ShardIndexError, ShardWriter
from pvi_pipeline.errors import UserError
from pvi_pipeline.schemas.cache import ENV_STATE_FEATURE, SCHEMA_VERSION, CacheLayout, FeatureSpec, UnitSpec

MANIFEST = "manifest.parquet"
BF16_NAN_BITS = 0x7FC0


class LeaseLost(RuntimeError):
    """Another worker took over this unit's lease: this worker must not commit it."""


class CorruptChunk(UserError):
    """A damaged file of a committed unit (`CacheStore.corrupt`). `where`: the unit, its episode,
    the samples and the file with what is wrong, without the advice (for lists of them)."""

    whole_shard = False  # True: a file holding many samples is damaged as a whole

    def __init__(self, message: str, unit: str, where: str):
        super().__init__(message)
        self.unit, self.where = unit, where


def array_name(unit: str) -> str:
    return f"ep_{unit}"


def _fill_value(dtype: str) -> Any:
    # NaN where the dtype has one, so a never-written chunk cannot pass for data (§4.6).
    if dtype == "uint16":
        return BF16_NAN_BITS
    if dtype.startswith("float"):
        return float("nan")
    if dtype == "bool":
        return False
    return -1


def sync_to_disk() -> None:
    """Flush every written file to disk, once per unit (zarr itself never fsyncs; §4.1).

    One `os.sync()` is one journal commit; an fsync per chunk file is one each. Measured on the
    2-core test machine: 160 files of 25 KB took 240-380 ms with per-file fsync, 10-16 ms with
    os.sync() (docs/reference/zarr_cache_bench.md §4.7 step 3 does the same)."""
    os.sync()


class CacheStore:
    """An opened store. Use `CacheStore.create(...)` (coordinator) or `CacheStore.open(path)`.

    Attributes: `.path`, `.layout` (CacheLayout), `.fingerprint`, `.encoders` (name -> spec dict),
    `.vlm`, `.window` (spec dict), `.stats` ({"state": {...}, "action": {...}}, plus
    "environment_state" when the store holds it), `.features` ({name: (shape, logical dtype)}),
    `.env_state_dim` (E, 0 for none), `.ledger`.
    """

    def __init__(self, path: Path, attrs: dict[str, Any], lease_timeout_s: float = 600.0):
        self.path = Path(path)
        self.attrs = attrs
        self.layout = CacheLayout.from_attrs(attrs)
        self.fingerprint: str = attrs["fingerprint"]
        self.stats: dict[str, dict[str, list[float]]] = attrs["stats"]
        self.ledger = Ledger(self.path, timeout_s=lease_timeout_s)

    # -- constructors ------------------------------------------------------------------------

    @classmethod
    def create(
        cls,
        path: str | os.PathLike,
        layout: CacheLayout,
        stats: dict[str, dict[str, list[float]]],
        units: list[UnitSpec],
        *,
        overwrite: bool = False,
        lease_timeout_s: float = 600.0,
    ) -> CacheStore:
        """Create the store (or open it if it exists with the same fingerprint).

        A store with another fingerprint is refused (UserError) unless `overwrite`, which deletes
        it first. Safe against concurrent creators: the first rename wins, the others open it.
        """
        import zarr

        path = Path(path)
        if path.exists() and any(path.iterdir()):
            if overwrite:
                shutil.rmtree(path)
            else:
                store = cls.open(path, lease_timeout_s=lease_timeout_s)
                store.check_layout(layout)
                return store
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.parent / f".{path.name}.creating-{uuid.uuid4().hex[:12]}"
        attrs = layout.model_dump(mode="json") | {"fingerprint": layout.fingerprint(), "stats": stats}
        root = zarr.open_group(str(tmp), mode="w-", zarr_format=3, attributes=attrs)
        for name in layout.features:
            root.create_group(name)
        Ledger.initialize(tmp, [u.model_dump() for u in units])
        _write_manifest(tmp, [])
        sync_to_disk()
        try:
            os.rename(tmp, path)
        except OSError:
            shutil.rmtree(tmp, ignore_errors=True)  # someone else created it first
            store = cls.open(path, lease_timeout_s=lease_timeout_s)
            store.check_layout(layout)
            return store
        return cls(path, attrs, lease_timeout_s)

    @classmethod
    def open(cls, path: str | os.PathLike, lease_timeout_s: float = 600.0) -> CacheStore:
        """Open an existing store; checks that it is a pvi cache of a schema version we read."""
        import zarr

        path = Path(path)
        if not (path / "zarr.json").exists():
            raise UserError(
                f"{path}: not a feature cache (no zarr.json). Create it with `pvi-pipeline extract`."
            )
        attrs = dict(zarr.open_group(str(path), mode="r").attrs)
        version = attrs.get("schema_version")
        if version != SCHEMA_VERSION or "fingerprint" not in attrs:
            raise UserError(
                f"{path}: cache schema version {version!r}, this pvi-pipeline reads version {SCHEMA_VERSION}; "
                "re-extract it (extract --overwrite)"
            )
        return cls(path, attrs, lease_timeout_s)

    def check_layout(self, layout: CacheLayout) -> None:
        """UserError naming what differs when `layout` (these settings) is not the store's.

        The chunk checksum and the shard size are the store's own: a re-run continues a store in
        the file layout it was made with (a store made before checksums or shards gets none), so
        they are not compared."""
        layout = layout.model_copy(
            update={"checksum": self.layout.checksum, "shard_samples": self.layout.shard_samples}
        )
        if self.fingerprint in (layout.fingerprint(), layout.fingerprint(with_roots=True)):
            return
        diffs = _differences(self.layout.identity_dict(), layout.identity_dict())
        shown = "; ".join(f"{k}: store {a} vs now {b}" for k, a, b in diffs[:4])
        more = f" (and {len(diffs) - 4} more)" if len(diffs) > 4 else ""
        raise UserError(
            f"{self.path}: the store was made with other settings (fingerprint {self.fingerprint}, "
            f"these settings give {layout.fingerprint()}): {shown or 'layout'}{more}. "
            "Use another --out for these settings, or the store's own settings to continue it; "
            "only if this cache is no longer needed, --overwrite deletes it and starts again."
        )

    # -- reading -----------------------------------------------------------------------------

    @property
    def encoders(self) -> dict[str, dict[str, Any]]:
        return self.layout.encoders

    @property
    def vlm(self) -> dict[str, Any]:
        return self.layout.vlm

    @property
    def window(self) -> dict[str, Any]:
        return self.layout.window

    @property
    def features(self) -> dict[str, tuple[tuple[int, ...], str]]:
        """name -> (per-sample shape, dtype) of what the loader hands out: a quantized feature's
        dequantized shape and dtype; its scales array is not listed (cache/quantize.py)."""
        return {
            n: (tuple(f.tensor_shape), f.tensor_dtype)
            for n, f in self.layout.features.items()
            if f.storage != "scale"
        }

    @property
    def env_state_dim(self) -> int:
        """Width E of the per-sample `environment_state`; 0 when the store has none (older stores,
        datasets without `observation.environment_state`)."""
        spec = self.layout.features.get(ENV_STATE_FEATURE)
        return int(spec.shape[0]) if spec is not None else 0

    def units(self) -> list[UnitSpec]:
        return [UnitSpec.model_validate(u) for u in self.ledger.units()]

    def array(self, feature: str, unit: str, mode: str = "r"):
        """The zarr array of one (feature, unit): shape [num_samples, *shape], stored dtype."""
        import zarr

        return zarr.open_array(str(self.path / feature / array_name(unit)), mode=mode)

    # Reads of committed units are checked (see cache/integrity.py): a missing, truncated or
    # undecodable chunk file, or values no encoder gives, is a UserError naming the file, the
    # unit, its episode and the sample, instead of fill values or a zarr traceback.

    def open_array(self, feature: str, unit: str):
        """`array(feature, unit)` of a committed unit, or a UserError naming it if it cannot be opened."""
        try:
            return self.array(feature, unit)
        except Exception as err:  # zarr's own errors for a missing or damaged zarr.json
            path = self.path / feature / array_name(unit) / "zarr.json"
            raise self.corrupt(unit, None, path, f"cannot be opened ({type(err).__name__}: {err})") from None

    def read_sample(self, feature: str, unit: str, row: int, array: Any = None) -> np.ndarray:
        """Sample `row` of a large feature of a committed unit, read from its chunk file (stored
        dtype, read-only). `array`: the opened `open_array(feature, unit)`, to skip its zarr.json."""
        array = array if array is not None else self.open_array(feature, unit)
        if array.shards is not None:
            return self._read_from_shard(feature, unit, array, row)[0]
        return self._read_chunk(feature, unit, array, (row, *(0,) * (array.ndim - 1)))[0]

    def read_unit(self, unit: str, features: list[str] | None = None) -> dict[str, np.ndarray]:
        """All samples of one committed unit, stored dtypes (bf16 as uint16 bits), checked."""
        names = features if features is not None else list(self.layout.features)
        return {n: self._read_array(n, unit) for n in names}

    def _read_array(self, feature: str, unit: str) -> np.ndarray:
        array = self.open_array(feature, unit)
        if self.layout.features[feature].large:  # each sample's chunk read and checked here
            if array.shards is not None:
                rows = range(array.shape[0])
                return np.concatenate([self._read_from_shard(feature, unit, array, r) for r in rows])
            return np.concatenate([self._read_chunk(feature, unit, array, c) for c in _chunk_coords(array)])
        folder = self.path / feature / array_name(unit)
        for coords in _chunk_coords(array):  # shards (small features): zarr checks their index
            path = folder / array.metadata.chunk_key_encoding.encode_chunk_key(coords)
            if not path.is_file():
                raise self.corrupt(unit, _rows_of(array, coords), path, "is missing (deleted?)")
        try:
            values = array[...]
        except Exception as err:  # zarr's own errors: a damaged shard fails its index checksum
            if "checksum" in str(err):  # zarr's crc32c codec (small features of new stores)
                shard = folder / array.metadata.chunk_key_encoding.encode_chunk_key((0,) * array.ndim)
                problem = "fails its crc32c checksum: its bytes changed after they were written"
                raise self.corrupt(unit, None, shard, problem) from None
            raise self.corrupt(unit, None, folder, f"does not decode ({type(err).__name__}: {err})") from None
        self._check_values(feature, unit, values, folder, first_row=0)
        return values

    def _read_chunk(self, feature: str, unit: str, array: Any, coords: tuple[int, ...]) -> np.ndarray:
        path = self._chunk_path(feature, unit, array, coords)
        rows = _rows_of(array, coords)
        try:
            values = decode_chunk(array, path.read_bytes())
        except FileNotFoundError:
            raise self.corrupt(unit, rows, path, "is missing (deleted?)") from None
        except ValueError as err:
            raise self.corrupt(unit, rows, path, str(err)) from None
        self._check_values(feature, unit, values, path, first_row=rows[0])
        return values

    def _read_from_shard(self, feature: str, unit: str, array: Any, row: int) -> np.ndarray:
        """Sample `row` (shape [1, ...]) of a sharded large feature: its bytes alone, through the
        shard index (read once per file), checked like a chunk file."""
        per_shard = array.shards[0]
        shard = row // per_shard
        path = self._chunk_path(feature, unit, array, (shard, *(0,) * (array.ndim - 1)))
        try:
            data = INDEX_CACHE.read(path, row - shard * per_shard, per_shard)
            values = decode_chunk(array, data)
        except (FileNotFoundError, ShardIndexError) as err:
            problem = "is missing (deleted?)" if isinstance(err, FileNotFoundError) else str(err)
            whole = self.corrupt(unit, _rows_of(array, (shard,)), path, problem)
            whole.whole_shard = True  # every sample of the shard is unreadable
            raise whole from None
        except ValueError as err:
            raise self.corrupt(unit, (row, row + 1), path, str(err)) from None
        self._check_values(feature, unit, values, path, first_row=row)
        return values

    def _chunk_path(self, feature: str, unit: str, array: Any, coords: tuple[int, ...]) -> Path:
        key = array.metadata.chunk_key_encoding.encode_chunk_key(coords)
        return self.path / feature / array_name(unit) / key

    def _check_values(self, feature: str, unit: str, values: np.ndarray, path: Path, first_row: int) -> None:
        bad = bad_rows(values, self.layout.features[feature].logical_dtype)
        if len(bad):
            row = first_row + int(bad[0])
            problem = f"holds NaN, inf or values beyond +-{VALUE_LIMIT:g} (no encoder gives them)"
            raise self.corrupt(unit, (row, row + 1), path, problem)

    def corrupt(self, unit: str, rows: tuple[int, int] | None, path: Path, problem: str) -> CorruptChunk:
        """The error for a damaged file of a committed unit: the store, the unit, its episode and
        dataset, the samples (rows [lo, hi) of the unit) and file, and how to extract it again."""
        spec = next((u for u in self.units() if u.id == unit), None)
        where = f"unit {unit}"
        if spec is not None:
            where += f" (episode {spec.episode_index} of {self.layout.datasets[spec.dataset_index].root})"
        if rows is not None:
            where += (
                f", sample {rows[0]}" if rows[1] - rows[0] == 1 else f", samples {rows[0]}..{rows[1] - 1}"
            )
        try:
            path = path.relative_to(self.path)
        except ValueError:
            pass
        where = f"{where}: {path} {problem}"
        return CorruptChunk(f"{self.path}: {where}; {self.redo_advice([unit])}", unit, where)

    def redo_advice(self, units: list[str]) -> str:
        """How to extract damaged units again: delete their done markers, re-run extract."""
        markers = " ".join(str(self.ledger.done_path(u)) for u in units)
        one = len(units) == 1
        return (
            f"to extract {'this unit' if one else 'these units'} again, delete {markers} "
            "and re-run the same `pvi-pipeline extract`"
        )

    def verify_unit(self, unit: str) -> list[CorruptChunk]:
        """Read and check every chunk file of one committed unit: each large feature's chunks
        (size, checksum, values), each small feature through zarr (its shard, values) and the
        index arrays against the done marker. One CorruptChunk per damaged file; [] if intact.
        Reads only: nothing is written or removed."""
        found: list[CorruptChunk] = []
        for name, spec in self.layout.features.items():
            try:
                array = self.open_array(name, unit)
                if not spec.large:
                    self._check_marker(name, unit, self._read_array(name, unit))
                    continue
            except CorruptChunk as err:
                found.append(err)
                continue
            if array.shards is not None:
                found += self._verify_shards(name, unit, array)
                continue
            for coords in _chunk_coords(array):
                try:
                    self._read_chunk(name, unit, array, coords)
                except CorruptChunk as err:
                    found.append(err)
        return found

    def _verify_shards(self, feature: str, unit: str, array: Any) -> list[CorruptChunk]:
        """Every sample of a sharded feature; a shard that is missing or whose index is damaged
        is one error for the whole shard (its samples cannot be told apart)."""
        found: list[CorruptChunk] = []
        for coords in _chunk_coords(array):
            lo, hi = _rows_of(array, coords)
            for row in range(lo, hi):
                try:
                    self._read_from_shard(feature, unit, array, row)
                except CorruptChunk as err:
                    found.append(err)
                    if err.whole_shard:
                        break  # one error for the shard
        return found

    def _check_marker(self, feature: str, unit: str, values: np.ndarray) -> None:
        """An index array (episode, frame, task) must say what the unit's done marker says (the
        loader checks the same against the manifest): their bytes have no checksum."""
        if feature not in ("episode_index", "frame_index", "task_index"):
            return
        try:
            said = read_json(self.ledger.done_path(unit))[feature]  # episode_index: one number
        except (OSError, ValueError, KeyError) as err:
            problem = f"cannot be read ({type(err).__name__}: {err})"
            raise self.corrupt(unit, None, self.ledger.done_path(unit), problem) from None
        want = np.broadcast_to(np.asarray(said, dtype=np.int64), np.shape(said) or values.shape)
        path = self.path / feature / array_name(unit)
        if want.shape != values.shape:
            raise self.corrupt(unit, None, path, f"holds {len(values)} samples, its done marker {len(want)}")
        wrong = np.flatnonzero(values != want)
        if len(wrong):
            row = int(wrong[0])
            problem = f"says {feature} {int(values[row])}, the unit's done marker says {int(want[row])}"
            raise self.corrupt(unit, (row, row + 1), path, problem)

    def manifest(self):
        """pyarrow.Table of committed samples: unit, dataset_index, episode_index, frame_index,
        task_index, sample (row inside the unit's arrays). Only these may be read."""
        import pyarrow.parquet as pq

        return pq.read_table(self.path / MANIFEST)

    def is_committed(self, unit: str) -> bool:
        """A unit is committed iff its done marker exists and every feature array is in place."""
        return self.ledger.is_done(unit) and all(
            (self.path / n / array_name(unit) / "zarr.json").exists() for n in self.layout.features
        )

    # -- writing (workers) -------------------------------------------------------------------

    def clear_unit(self, unit: str) -> None:
        """Remove every trace of an uncommitted unit (temp folders, unmarked arrays). Call only
        while holding the unit's lease."""
        if self.ledger.is_done(unit):
            return
        for name in self.layout.features:
            folder = self.path / name
            for entry in os.listdir(folder):
                if entry == array_name(unit) or entry.startswith(f".tmp-{array_name(unit)}-"):
                    shutil.rmtree(folder / entry, ignore_errors=True)

    def unit_writer(self, unit: UnitSpec) -> UnitWriter:
        """A writer for one unit's arrays (stream large features in, then `commit`)."""
        return UnitWriter(self, unit)

    def write_unit(
        self,
        unit: UnitSpec,
        arrays: dict[str, np.ndarray],
        *,
        lease: Lease | None = None,
        extra: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """Write, publish and mark one unit. `arrays`: feature -> [num_samples, *shape] in the
        stored dtype. Returns the done marker. Raises LeaseLost if `lease` was taken over."""
        return self.unit_writer(unit).commit(arrays, lease=lease, extra=extra)

    def rebuild_manifest(self):
        """Regenerate manifest.parquet from the done markers (never appended; §4.7)."""
        order = {u.id: i for i, u in enumerate(self.units())}
        markers = [m for uid, m in self.ledger.done().items() if uid in order and self.is_committed(uid)]
        markers.sort(key=lambda m: order[m["unit"]])
        return _write_manifest(self.path, markers)

    def sweep_litter(self, min_age_s: float = 60.0) -> int:
        """Remove temp files/folders of units nobody holds (killed writers). Returns the count."""
        removed = 0
        now = time.time()
        claimed = {u for u, info in self.ledger.claimed().items() if not info["stale"]}
        for name in self.layout.features:
            folder = self.path / name
            for entry in os.listdir(folder):
                if entry.startswith(".tmp-ep_"):
                    unit = entry[len(".tmp-ep_") : entry.rindex("-")]
                    if unit not in claimed:
                        shutil.rmtree(folder / entry, ignore_errors=True)
                        removed += 1
        for dirpath, _dirs, files in os.walk(self.path / LEDGER_DIR):
            for f in files:
                p = Path(dirpath) / f
                if f.endswith(".tmp") and now - p.stat().st_mtime > min_age_s:
                    p.unlink(missing_ok=True)
                    removed += 1
        # Leases a killed holder left on a unit that is committed since: nobody will claim it
        # again, so nobody else would ever remove them.
        for unit, info in self.ledger.claimed().items():
            if info["stale"] and self.ledger.is_done(unit):
                shutil.rmtree(self.ledger.leases.folder / unit, ignore_errors=True)
                removed += 1
        return removed


class UnitWriter:
    """Writes one unit into `<feature>/.tmp-ep_<unit>-<uuid>/` folders, then publishes it at once.

        w = store.unit_writer(unit)
        w.write("vjepa2", lo, block)        # large features, any sample ranges, as they come
        marker = w.commit(rest, lease=...)   # every other feature; sync, rename, done marker

    Not thread-safe: call it from one thread at a time (extract uses one I/O thread). Every
    sample of a streamed feature must have been written before `commit`, so a chunk can never
    be missing (it would read as fill). On any error the temp folders are removed.
    """

    def __init__(self, store: CacheStore, unit: UnitSpec):
        self.store, self.unit = store, unit
        self.tmps: dict[str, Path] = {}
        self._arrays: dict[str, Any] = {}
        self._covered: dict[str, np.ndarray] = {}  # feature -> which samples were written
        self._shards: dict[tuple[str, int], ShardWriter] = {}  # open shard files of large features
        self.write_s = 0.0
        store.clear_unit(unit.id)

    def _check(self, name: str, data: np.ndarray, rows: int) -> None:
        spec = self.store.layout.features.get(name)
        if spec is None:
            raise ValueError(f"unit {self.unit.id}: feature {name} is not in the store")
        want = (rows, *spec.shape)
        if tuple(data.shape) != want or str(data.dtype) != spec.dtype:
            raise ValueError(
                f"unit {self.unit.id}, feature {name}: got {data.dtype}{list(data.shape)}, "
                f"expected {spec.dtype}{list(want)}"
            )

    def _array(self, name: str):
        if name not in self._arrays:
            import zarr

            spec = self.store.layout.features[name]
            shape = (self.unit.num_samples, *spec.shape)
            per_shard = self.store.layout.shard_samples
            # small features: the whole episode in one shard file, written in one call; large
            # ones: `shard_samples` samples per shard file (or a file each), written directly
            shards = (
                shape if not spec.large else (min(per_shard, shape[0]), *spec.shape) if per_shard else None
            )
            tmp = self.store.path / name / f".tmp-{array_name(self.unit.id)}-{uuid.uuid4().hex[:12]}"
            self.tmps[name] = tmp
            self._arrays[name] = zarr.create_array(
                store=str(tmp),
                shape=shape,
                # small features of new stores: the unit in one chunk (zarr encodes a chunk in
                # Python: a chunk per sample cost ~0.35 ms per sample and feature to write)
                chunks=shape
                if not spec.large and self.store.layout.checksum == "crc32c"
                else (1, *spec.shape),
                shards=shards,
                dtype=spec.dtype,
                fill_value=_fill_value(spec.dtype),
                compressors=_compressors(self.store.layout, spec) or None,
                chunk_key_encoding={"name": "default", "separator": "."},
                attributes={"logical_dtype": spec.logical_dtype, "unit": self.unit.id},
                config={"write_empty_chunks": True},
                zarr_format=3,
            )
            self._covered[name] = np.zeros(self.unit.num_samples, dtype=bool)
        return self._arrays[name]

    def write(self, name: str, lo: int, data: np.ndarray) -> None:
        """Samples [lo, lo + len(data)) of a large feature (whole chunks: one file per sample)."""
        if not self.store.layout.features[name].large:
            raise ValueError(f"unit {self.unit.id}: {name} is written whole by commit(), not streamed")
        self._check(name, data, len(data))
        if lo < 0 or lo + len(data) > self.unit.num_samples:
            raise ValueError(f"unit {self.unit.id}, feature {name}: rows {lo}..{lo + len(data)} out of range")
        t0 = time.perf_counter()
        try:
            self._store(name, lo, data)
        except BaseException:
            self.abort()
            raise
        self._covered[name][lo : lo + len(data)] = True
        self.write_s += time.perf_counter() - t0

    def _store(self, name: str, lo: int, data: np.ndarray) -> None:
        array = self._array(name)
        large = self.store.layout.features[name].large
        if large and array.shards is not None:
            self._write_shard_chunks(name, array, lo, data)
        elif large and _uncompressed(array):
            self._write_chunk_files(name, array, lo, data)
        else:
            array[lo : lo + len(data)] = data

    def _write_shard_chunks(self, name: str, array: Any, lo: int, data: np.ndarray) -> None:
        """Each sample's encoded chunk appended to its shard file (cache/shards.py), which stays
        open until `commit` writes its index: batches of one shard may come in any order."""
        data = np.ascontiguousarray(data, dtype=data.dtype.newbyteorder("<"))
        compressed, checksummed = codec_chain(chunk_codecs(array))
        per_shard = array.shards[0]
        zeros = (0,) * (data.ndim - 1)
        encode_key = array.metadata.chunk_key_encoding.encode_chunk_key
        for i, sample in enumerate(data, start=lo):
            shard = i // per_shard
            writer = self._shards.get((name, shard))
            if writer is None:
                path = self.tmps[name] / encode_key((shard, *zeros))
                writer = self._shards[(name, shard)] = ShardWriter(path, per_shard)
            writer.add(i - shard * per_shard, encode_chunk(sample, compressed, checksummed))

    def _write_chunk_files(self, name: str, array: Any, lo: int, data: np.ndarray) -> None:
        """Each sample's chunk file written directly: the bytes zarr writes for a chunk with the
        little-endian bytes codec and, where the chain has it, the crc32c codec (its 4 bytes
        after the sample's; tests/test_cache_store.py compares the files). Zarr's own
        write runs about 1 ms of Python per chunk (event loop, `to_thread`, temp + rename), and
        Python on the I/O thread holds the GIL the encoder thread needs between torch ops.
        No per-file atomicity is needed: the whole folder is published by one rename."""
        data = np.ascontiguousarray(data, dtype=data.dtype.newbyteorder("<"))
        zeros = (0,) * (data.ndim - 1)
        encode_key = array.metadata.chunk_key_encoding.encode_chunk_key
        folder = self.tmps[name]
        checksummed = codec_chain(array.metadata.codecs)[1]
        for i, sample in enumerate(data, start=lo):
            with open(folder / encode_key((i, *zeros)), "wb") as f:
                for part in encode_chunk(sample, False, checksummed):
                    f.write(part)

    def abort(self) -> None:
        for shard in self._shards.values():
            shard.discard()
        for tmp in self.tmps.values():
            shutil.rmtree(tmp, ignore_errors=True)

    def commit(
        self,
        arrays: dict[str, np.ndarray],
        *,
        lease: Lease | None = None,
        extra: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """Write the features not streamed yet (`arrays`: feature -> [num_samples, *shape]), sync
        once, check the lease, rename every temp folder into place, write the done marker.
        Returns the marker (its "timings" get write_s / sync_s). Raises LeaseLost."""
        unit, specs = self.unit, self.store.layout.features
        try:
            streamed = {n for n in self._arrays if specs[n].large}
            given = set(arrays)
            if given & streamed or (given | streamed) != set(specs):
                raise ValueError(
                    f"unit {unit.id}: features {sorted(given | streamed)} do not match the store's {sorted(specs)}"
                )
            for name, data in arrays.items():
                self._check(name, data, unit.num_samples)
            gaps = [n for n in streamed if not self._covered[n].all()]
            if gaps:
                raise ValueError(f"unit {unit.id}: samples of {sorted(gaps)} were never written")
            t0 = time.perf_counter()
            for name, data in arrays.items():
                self._store(name, 0, data)
            for shard in self._shards.values():
                shard.close()  # writes its index
            t1 = time.perf_counter()
            sync_to_disk()
            t2 = time.perf_counter()
            if lease is not None and not lease.is_current():
                raise LeaseLost(f"unit {unit.id}: lease taken over by another worker")
            for name, tmp in self.tmps.items():
                os.rename(tmp, self.store.path / name / array_name(unit.id))
        except BaseException:
            self.abort()
            raise
        # A crash before the marker is durable leaves renamed but unmarked arrays: not committed
        # (is_committed needs both), cleared and redone on the next run.
        extra = dict(extra or {})
        extra["timings"] = dict(extra.get("timings", {})) | {
            "write_s": self.write_s + (t1 - t0),
            "sync_s": t2 - t1,
        }
        marker = {
            "unit": unit.id,
            "dataset_index": unit.dataset_index,
            "episode_index": unit.episode_index,
            "num_samples": unit.num_samples,
            "frame_index": [int(i) for i in arrays["frame_index"]],
            "task_index": [int(i) for i in arrays["task_index"]],
            "bytes": int(sum(self._covered[n].size * specs[n].bytes_per_sample for n in specs)),
            "committed_at": time.time(),
            "worker": {"host": socket.gethostname(), "pid": os.getpid()},
            "fingerprint": self.store.fingerprint,
        } | extra
        self.store.ledger.mark_done(unit.id, marker)
        return marker


def _chunk_coords(array: Any) -> list[tuple[int, ...]]:
    """Grid coordinates of every chunk file (shard file, for sharded arrays) of a zarr array."""
    outer = array.metadata.chunk_grid.chunk_shape
    counts = [-(-size // step) for size, step in zip(array.shape, outer, strict=True)]
    return list(itertools.product(*(range(n) for n in counts)))


def _rows_of(array: Any, coords: tuple[int, ...]) -> tuple[int, int]:
    """Rows [lo, hi) (samples of the unit) that the chunk or shard file at `coords` holds."""
    step = array.metadata.chunk_grid.chunk_shape[0]
    return coords[0] * step, min(array.shape[0], (coords[0] + 1) * step)


def _compressors(layout: CacheLayout, spec: FeatureSpec) -> list[Any]:
    """The bytes-to-bytes codecs of a feature's chunks: for large features blosc with
    `--compress`, then crc32c where the store has checksums (last, over the bytes as stored:
    zarr checks it before it decodes). Small features: crc32c where the store has checksums."""
    from zarr.codecs import Crc32cCodec

    codecs: list[Any] = []
    if spec.large and layout.compress:
        codecs.append(blosc_codec())
    if layout.checksum == "crc32c":
        codecs.append(Crc32cCodec())
    return codecs


def _uncompressed(array: Any) -> bool:
    """True when a chunk file is the chunk's little-endian bytes, with or without the crc32c
    codec's 4 bytes after them (no compressor, no filter)."""
    try:
        return not codec_chain(array.metadata.codecs)[0]
    except ValueError:  # a chain the direct writer does not know: zarr writes it
        return False


def _write_manifest(root: Path, markers: list[dict[str, Any]]):
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols: dict[str, list] = {
        k: [] for k in ("unit", "dataset_index", "episode_index", "frame_index", "task_index", "sample")
    }
    for m in markers:
        n = m["num_samples"]
        cols["unit"] += [m["unit"]] * n
        cols["dataset_index"] += [m["dataset_index"]] * n
        cols["episode_index"] += [m["episode_index"]] * n
        cols["frame_index"] += m["frame_index"]
        cols["task_index"] += m["task_index"]
        cols["sample"] += list(range(n))
    schema = pa.schema(
        [
            ("unit", pa.string()),
            ("dataset_index", pa.int32()),
            ("episode_index", pa.int64()),
            ("frame_index", pa.int64()),
            ("task_index", pa.int64()),
            ("sample", pa.int64()),
        ]
    )
    table = pa.table(cols, schema=schema)
    with replacing(root / MANIFEST) as tmp:
        pq.write_table(table, tmp)
    return table


def feature_spec_for(name: str, shape: tuple[int, ...], logical_dtype: str, source: str) -> FeatureSpec:
    """A FeatureSpec with the stored dtype (bf16 -> uint16 bits) and the chunking by source:
    encoder and VLM features (MBs per sample at paper sizes) get one chunk per sample (sharded), the
    data arrays (state, action, masks, indices: bytes per sample) one shard per episode."""
    stored = "uint16" if logical_dtype == "bfloat16" else logical_dtype
    return FeatureSpec(
        name=name,
        shape=list(shape),
        dtype=stored,
        logical_dtype=logical_dtype,
        large=source != "data",
        source=source,
    )


def _differences(a: Any, b: Any, where: str = "") -> list[tuple[str, str, str]]:
    """(dotted key, value in a, value in b) of every leaf where two JSON-like values differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            key = f"{where}.{k}" if where else str(k)
            if k not in a or k not in b:
                out.append((key, repr(a.get(k, "(none)")), repr(b.get(k, "(none)"))))
            else:
                out += _differences(a[k], b[k], key)
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [
            d for i, (x, y) in enumerate(zip(a, b, strict=True)) for d in _differences(x, y, f"{where}[{i}]")
        ]
    return [] if a == b else [(where, repr(a), repr(b))]
