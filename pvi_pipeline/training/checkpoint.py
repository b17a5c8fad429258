"""Atomic checkpoints: `checkpoints/<step>/{model.safetensors, training_state.pt}` plus `checkpoints/last`.

A checkpoint is written into a hidden temporary folder, fsynced, then renamed into place; `last`
is replaced atomically after that. A folder that exists under its final name is therefore
complete, and a crash mid-write leaves only a `.tmp-*` folder that readers skip (and the next
save removes).
"""

from __future__ import annotations

import os
import random
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from pvi_pipeline.atomic import write_text_atomic
from pvi_pipeline.errors import UserError

MODEL_FILE = "model.safetensors"
STATE_FILE = "training_state.pt"
LAST_FILE = "last"
TMP_PREFIX = ".tmp-"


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
        return self.path / STATE_FILE

    def metadata(self) -> dict[str, str]:
        with safe_open(str(self.model_file), framework="pt") as f:
            return dict(f.metadata() or {})

    def load_weights(self, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
        from safetensors.torch import load_file

        return load_file(str(self.model_file), device=str(device))

    def identity(self) -> dict:
        """{"step", "weights_sha256"}: which weights these are (sha256 of the model file, 16 hex),
        recorded by eval so that a resumed eval never mixes rollouts of different weights."""
        import hashlib

        with open(self.model_file, "rb") as f:
            return {"step": self.step, "weights_sha256": hashlib.file_digest(f, "sha256").hexdigest()[:16]}

    def load_training_state(self, mmap: bool = False) -> dict:
        """mmap: map the file instead of reading it (a cheap check that it opens; torch finds a
        truncated zip at once)."""
        # Our own file (optimizer state, RNG states, loader position): not an untrusted download.
        return torch.load(self.state_file, map_location="cpu", weights_only=False, mmap=mmap)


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
        torch.save(training_state, tmp / STATE_FILE)
        for f in (MODEL_FILE, STATE_FILE):
            _fsync_file(tmp / f)
        _fsync_dir(tmp)
    except (OSError, RuntimeError) as err:  # torch.save reports a full disk as a RuntimeError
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


def _is_complete(path: Path) -> bool:
    if not ((path / MODEL_FILE).is_file() and (path / STATE_FILE).is_file()):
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


def last_checkpoint(ckpt_root: Path) -> Checkpoint | None:
    """The checkpoint `last` names if it is complete, else the newest complete one, else None."""
    last = ckpt_root / LAST_FILE
    if last.is_file():
        name = last.read_text().strip()
        if name.isdigit() and _is_complete(ckpt_root / name):
            return Checkpoint(int(name), ckpt_root / name)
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
            ckpt.load_training_state(mmap=True)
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
        ckpt = last_checkpoint(path / "checkpoints")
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
