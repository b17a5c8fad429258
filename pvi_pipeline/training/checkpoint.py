"""Atomic checkpoints: `checkpoints/<step>/{model.safetensors, training_state.safetensors,
checksums.json}` plus `checkpoints/last`.

A checkpoint is written into a hidden temporary folder, fsynced, then renamed into place; `last`
is replaced atomically after that. A folder that exists under its final name is therefore
complete, and a crash mid-write leaves only a `.tmp-*` folder that readers skip (and the next
save removes).

Integrity: checksums.json records the sha256 of each file as written; loading the weights or the
training state checks it, so a flipped byte is refused by name instead of trained or evaluated.
No pickle: the training state is tensors in safetensors plus a JSON tree in its metadata
(`state_codec`). Checkpoints from before (training_state.pt, no checksums) still load: the
weights with a warning, the old state with `torch.load(weights_only=True)` and only numpy's
array types allowed, so it cannot run code either.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from pvi_pipeline.atomic import write_text_atomic
from pvi_pipeline.errors import UserError
from pvi_pipeline.training import state_codec

MODEL_FILE = "model.safetensors"
STATE_FILE = "training_state.safetensors"
LEGACY_STATE_FILE = "training_state.pt"  # pickled; written before checkpoints avoided pickle
CHECKSUM_FILE = "checksums.json"
LAST_FILE = "last"
TMP_PREFIX = ".tmp-"
_STATE_KEY = "training_state"  # the JSON tree's key in the state file's safetensors metadata

_warned_unchecked: set[Path] = set()  # old checkpoints named once per process, not per load


def sha256_file(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def step_dirname(step: int) -> str:
    # Zero-padded so that `ls` sorts by step (LeRobot pads to 6 digits too).
    return f"{step:06d}"


@dataclass
class Checkpoint:
    step: int
    path: Path

    @property
    def model_file(self) -> Path:
        return self.path / MODEL_FILE

    @property
    def state_file(self) -> Path:
        """The training state: training_state.safetensors, or an old checkpoint's .pt."""
        new = self.path / STATE_FILE
        legacy = self.path / LEGACY_STATE_FILE
        return legacy if legacy.is_file() and not new.is_file() else new

    def metadata(self) -> dict[str, str]:
        with safe_open(str(self.model_file), framework="pt") as f:
            return dict(f.metadata() or {})

    def load_weights(self, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
        """The weights, after checking their sha256 against the one recorded at save time."""
        from safetensors.torch import load_file

        self.verify(MODEL_FILE)
        return load_file(str(self.model_file), device=str(device))

    def recorded_checksums(self) -> dict[str, str] | None:
        """{file name: sha256} written with the checkpoint; None for a checkpoint from before."""
        path = self.path / CHECKSUM_FILE
        if not path.is_file():
            return None
        try:
            recorded = json.loads(path.read_text())["sha256"]
        except (ValueError, KeyError, TypeError) as err:
            raise UserError(
                f"{path}: not a checksum record ({err}); the checkpoint folder is damaged"
            ) from err
        if not isinstance(recorded, dict):
            raise UserError(f"{path}: not a checksum record; the checkpoint folder is damaged")
        return recorded

    def verify(self, name: str) -> None:
        """UserError when file `name` of this checkpoint differs from the sha256 recorded at save."""
        recorded = self.recorded_checksums()
        path = self.path / name
        if recorded is None:
            if self.path not in _warned_unchecked:
                _warned_unchecked.add(self.path)
                print(
                    f"warning: {self.path}: no {CHECKSUM_FILE} (a checkpoint from an older version); "
                    "its files are loaded unchecked",
                    file=sys.stderr,
                )
            return
        expected = recorded.get(name)
        if expected is None:
            raise UserError(
                f"{self.path / CHECKSUM_FILE}: records no sha256 for {name}; the checkpoint is damaged"
            )
        actual = sha256_file(path)
        if actual != expected:
            raise UserError(
                f"{path}: sha256 is {actual}, but {expected} was recorded when it was saved; the file "
                f"is damaged or was changed: restore it from a copy, or retrain (a run's --resume "
                f"falls back to the previous checkpoint once {self.path.name} is deleted)"
            )

    def identity(self) -> dict:
        """{"step", "weights_sha256"}: which weights these are (sha256 of the model file, 16 hex),
        recorded by eval so that a resumed eval never mixes rollouts of different weights."""
        return {"step": self.step, "weights_sha256": sha256_file(self.model_file)[:16]}

    def load_training_state(self) -> dict:
        """Optimizer, scheduler, RNG states and loader position; nothing is unpickled."""
        if self.state_file.name == LEGACY_STATE_FILE:
            return _load_legacy_state(self.state_file)
        self.verify(STATE_FILE)
        with safe_open(str(self.state_file), framework="pt") as f:
            tree = (f.metadata() or {}).get(_STATE_KEY)
            tensors = {k: f.get_tensor(k) for k in f.keys()}
        if tree is None:
            raise UserError(
                f"{self.state_file}: no '{_STATE_KEY}' record in its metadata; not a training state"
            )
        return state_codec.decode(json.loads(tree), tensors)

    def check_training_state(self) -> None:
        """Raises when the training state would not load (checksum, header); reads no tensors
        of a current checkpoint (the loop loads the one chosen)."""
        if self.state_file.name == LEGACY_STATE_FILE:
            _load_legacy_state(self.state_file, mmap=True)
            return
        self.verify(STATE_FILE)
        with safe_open(str(self.state_file), framework="pt") as f:
            json.loads((f.metadata() or {})[_STATE_KEY])


def _load_legacy_state(path: Path, mmap: bool = False) -> dict:
    """An old checkpoint's training_state.pt, read by torch's weights-only unpickler: tensors,
    Python containers and numpy arrays (numpy's RNG key) only, so a crafted file runs no code."""
    reconstruct = np.ndarray(0).__reduce__()[0]  # numpy's array unpickling function
    try:
        with torch.serialization.safe_globals([reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32))]):
            return torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as err:  # noqa: BLE001 - torn zip, unknown global: this state cannot be used
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise UserError(
            f"{path}: this old-format training state does not load with torch's weights-only "
            f"unpickler ({first[:200]}); nothing in it was run; start the run again with --overwrite"
        ) from err


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    with open(path, "rb+") as f:
        os.fsync(f.fileno())


def save_checkpoint(
    ckpt_root: Path,
    step: int,
    weights: dict[str, torch.Tensor],
    metadata: dict[str, str],
    training_state: dict,
) -> Checkpoint:
    """Write one checkpoint atomically and point `last` at it. Returns the final checkpoint."""
    ckpt_root.mkdir(parents=True, exist_ok=True)
    for stale in ckpt_root.glob(TMP_PREFIX + "*"):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = ckpt_root / f"{TMP_PREFIX}{step_dirname(step)}-{os.getpid()}"
    tmp.mkdir()
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in weights.items()}
    try:
        save_file(tensors, str(tmp / MODEL_FILE), metadata={k: str(v) for k, v in metadata.items()})
        _save_training_state(tmp / STATE_FILE, training_state)
        _write_checksums(tmp, (MODEL_FILE, STATE_FILE))
        for f in (MODEL_FILE, STATE_FILE, CHECKSUM_FILE):
            _fsync_file(tmp / f)
        _fsync_dir(tmp)
    except (OSError, SafetensorError) as err:  # safetensors reports a full disk as its own error
        shutil.rmtree(tmp, ignore_errors=True)
        previous = last_checkpoint(ckpt_root)
        kept = f"checkpoint {previous.path.name} is intact; " if previous else ""
        raise UserError(
            f"{ckpt_root / step_dirname(step)}: cannot write the checkpoint of step {step} ({err}); "
            f"{kept}free space and run again with --resume"
        ) from err
    final = ckpt_root / step_dirname(step)
    if final.exists():  # the same step saved again (e.g. pre-empted right at a checkpoint step)
        old = ckpt_root / f"{TMP_PREFIX}old-{step_dirname(step)}-{os.getpid()}"
        final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        tmp.rename(final)
    write_text_atomic(ckpt_root / LAST_FILE, step_dirname(step) + "\n", fsync=True)
    _fsync_dir(ckpt_root)
    return Checkpoint(step, final)


def _save_training_state(path: Path, state: dict) -> None:
    tree, tensors = state_codec.encode(state)
    save_file(tensors, str(path), metadata={_STATE_KEY: json.dumps(tree)})


def _write_checksums(folder: Path, names: tuple[str, ...]) -> None:
    """sha256 of each file as written, read back from disk (what a later load will hash)."""
    record = {"sha256": {name: sha256_file(folder / name) for name in names}}
    (folder / CHECKSUM_FILE).write_text(json.dumps(record, indent=2) + "\n")


def has_training_state(path: Path) -> bool:
    """A checkpoint folder's training state is there (current or old format)."""
    return (path / STATE_FILE).is_file() or (path / LEGACY_STATE_FILE).is_file()


def _is_complete(path: Path) -> bool:
    if not ((path / MODEL_FILE).is_file() and has_training_state(path)):
        return False
    try:  # a readable safetensors header: not a torn copy
        with safe_open(str(path / MODEL_FILE), framework="pt") as f:
            f.keys()
    except Exception:
        return False
    return True


def list_checkpoints(ckpt_root: Path) -> list[Checkpoint]:
    """Complete checkpoints, oldest first."""
    if not ckpt_root.is_dir():
        return []
    found = []
    for p in ckpt_root.iterdir():
        if p.is_dir() and p.name.isdigit() and _is_complete(p):
            found.append(Checkpoint(int(p.name), p))
    return sorted(found, key=lambda c: c.step)


def last_checkpoint(ckpt_root: Path, strict: bool = False) -> Checkpoint | None:
    """The checkpoint `last` names if it is complete, else the newest complete one, else None.

    strict: for the stages that use a run's weights (eval, serve, a fine-tune's base): when
    `last` names a checkpoint whose files are gone or damaged, raise instead of silently
    falling back to an older step.
    """
    last = ckpt_root / LAST_FILE
    if last.is_file():
        name = last.read_text().strip()
        if name.isdigit() and _is_complete(ckpt_root / name):
            return Checkpoint(int(name), ckpt_root / name)
        if strict and name.isdigit():
            raise UserError(
                f"{ckpt_root / name}: checkpoints/last names step {int(name)}, but its files are missing "
                f"or damaged ({MODEL_FILE} must open); `train --resume` redoes it from the newest intact "
                "checkpoint"
            )
    found = list_checkpoints(ckpt_root)
    return found[-1] if found else None


def newest_resumable(ckpt_root: Path) -> Checkpoint | None:
    """For --resume: the newest checkpoint whose weights and training state both open (the
    weights' safetensors header is checked by list_checkpoints, the training state is mapped, not
    read: the loop loads the one chosen).

    A newer one that does not open (a truncated copy, a disk error) is named on stderr and
    skipped; it stays on disk for inspection until the run saves that step again. None when the
    run has no checkpoint yet (killed before the first); UserError when none of them loads.
    """
    found = list_checkpoints(ckpt_root)
    for ckpt in reversed(found):
        try:
            ckpt.check_training_state()
        except Exception as err:  # noqa: BLE001 - any unreadable file means: try an older one
            print(
                f"warning: {ckpt.path}: cannot resume from it ({type(err).__name__}: {err}); "
                "trying the previous checkpoint",
                file=sys.stderr,
            )
            continue
        return ckpt
    if found:
        raise UserError(
            f"{ckpt_root}: none of the {len(found)} checkpoints loads (see the warnings above); "
            "start the run again with --overwrite"
        )
    return None


def require_checkpoint(path: Path) -> Checkpoint:
    """A run dir (its last checkpoint) or a checkpoint dir, as a Checkpoint; UserError otherwise."""
    path = Path(path)
    if (path / "checkpoints").is_dir():
        ckpt = last_checkpoint(path / "checkpoints", strict=True)
        if ckpt is None:
            raise UserError(f"{path}: run has no complete checkpoint under checkpoints/")
        return ckpt
    if path.is_dir() and path.name.isdigit() and _is_complete(path):
        return Checkpoint(int(path.name), path)
    raise UserError(f"{path}: neither a run directory with checkpoints/ nor a complete checkpoint folder")


# --- RNG state -----------------------------------------------------------------------------------


def capture_rng() -> dict:
    """Every global RNG the training step may touch (dropout uses torch's)."""
    state = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
