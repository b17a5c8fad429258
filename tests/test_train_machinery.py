"""The trainer's machinery on a small torch model: LR schedule, atomic checkpoints, exact resume,
pre-emption by signal, frozen parameters. (The real action head and cache: test_train_stage.py.)"""

from __future__ import annotations

import math
import os
import signal

import numpy as np
import pytest
import torch

from pvi_pipeline.schemas import keys
from pvi_pipeline.schemas.run import TrainConfig
from pvi_pipeline.training.checkpoint import last_checkpoint, list_checkpoints, save_checkpoint
from pvi_pipeline.training.loop import train_loop
from pvi_pipeline.training.metrics import read_metrics
from pvi_pipeline.training.optim import make_scheduler, warmup_steps


class SmallPolicy(torch.nn.Module):
    """Noise, dropout and a frozen layer: every source of state a resume must restore."""

    def __init__(self, signal_at: int | None = None):
        super().__init__()
        self.frozen = torch.nn.Linear(4, 4)
        self.frozen.requires_grad_(False)
        self.enc = torch.nn.Linear(4, 32)
        self.drop = torch.nn.Dropout(0.2)
        self.dec = torch.nn.Linear(32, 4)
        self.calls = 0
        self.signal_at = signal_at

    def loss(self, batch):
        self.calls += 1
        if self.signal_at is not None and self.calls == self.signal_at:
            os.kill(os.getpid(), signal.SIGTERM)
        x = self.frozen(batch[keys.B_STATE]) + 0.1 * torch.randn_like(batch[keys.B_STATE])
        pred = self.dec(self.drop(torch.relu(self.enc(x))))
        err = ((pred - batch[keys.B_ACTION]) ** 2).mean(-1) * batch[keys.B_ACTION_MASK]
        return err.sum() / batch[keys.B_ACTION_MASK].sum(), {}

    def trainable(self):
        return [(n, p) for n, p in self.named_parameters() if p.requires_grad]


class ArrayLoader:
    """Infinite shuffled batches over in-memory arrays, with an exact position for resume."""

    def __init__(self, n=64, batch_size=8, seed=0):
        g = np.random.default_rng(123)
        self.state = torch.tensor(g.normal(size=(n, 4)), dtype=torch.float32)
        self.action = torch.tensor(g.normal(size=(n, 4)), dtype=torch.float32) + self.state
        self.mask = torch.tensor(g.random(n) > 0.2)
        self.batch_size, self.seed, self.epoch, self.pos = batch_size, seed, 0, 0

    def __iter__(self):
        while True:
            order = np.random.default_rng(self.seed + self.epoch).permutation(len(self.state))
            while self.pos + self.batch_size <= len(order):
                idx = torch.as_tensor(order[self.pos : self.pos + self.batch_size])
                self.pos += self.batch_size
                yield {
                    keys.B_STATE: self.state[idx],
                    keys.B_ACTION: self.action[idx],
                    keys.B_ACTION_MASK: self.mask[idx],
                }
            self.epoch, self.pos = self.epoch + 1, 0

    def state_dict(self):
        return {"epoch": self.epoch, "pos": self.pos}

    def load_state_dict(self, sd):
        self.epoch, self.pos = sd["epoch"], sd["pos"]


def _cfg(tmp_path, **kw):
    base = dict(
        caches=["unused"],
        method="base",
        out=str(tmp_path),
        steps=30,
        batch_size=8,
        lr=3e-3,
        checkpoint_every=7,
        log_every=1,
        warmup_ratio=0.1,
    )
    return TrainConfig(**(base | kw))


def _train(run_dir, stop_after=None, resume=False, signal_at=None):
    torch.manual_seed(0)
    policy = SmallPolicy(signal_at)
    loader = ArrayLoader()
    ckpt = last_checkpoint(run_dir / "checkpoints") if resume else None
    res = train_loop(
        policy,
        policy.trainable(),
        loader,
        _cfg(run_dir),
        run_dir,
        resume_from=ckpt,
        stop_after=stop_after,
        progress=False,
    )
    return policy, res


def test_lr_schedule_is_hf_warmup_cosine():
    cfg = TrainConfig(caches=["x"], method="base", out="x", steps=100, warmup_ratio=0.05, lr=2.0)
    assert warmup_steps(cfg) == 5  # HF: ceil(max_steps * warmup_ratio)
    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=cfg.lr)
    scheduler = make_scheduler(optimizer, cfg)
    lrs = []
    for _ in range(101):
        lrs.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    assert lrs[0] == 0.0 and lrs[2] == pytest.approx(0.8) and lrs[5] == pytest.approx(2.0)
    assert lrs[52] == pytest.approx(2.0 * 0.5 * (1 + math.cos(math.pi * 47 / 95)))
    assert lrs[100] == pytest.approx(0.0, abs=1e-12)


def test_resume_reproduces_uninterrupted_run_bit_for_bit(tmp_path):
    full_policy, full = _train(tmp_path / "full")
    _, part = _train(tmp_path / "split", stop_after=10)  # checkpoint at 7 and at 10
    assert part.step == 10
    # a torn checkpoint (temp folder from a crash) and a later half-written step must be ignored
    (tmp_path / "split/checkpoints/.tmp-000014-999").mkdir()
    (tmp_path / "split/checkpoints/000014").mkdir()
    assert last_checkpoint(tmp_path / "split/checkpoints").step == 10
    resumed_policy, resumed = _train(tmp_path / "split", resume=True)
    assert resumed.step == 30
    assert full.losses[10:] == resumed.losses  # bit-identical loss curve
    for (n, a), (_, b) in zip(
        full_policy.state_dict().items(), resumed_policy.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), n
    full_curve = [r["loss"] for r in read_metrics(tmp_path / "full")]
    assert [r["loss"] for r in read_metrics(tmp_path / "split")] == full_curve
    assert [c.step for c in list_checkpoints(tmp_path / "full/checkpoints")] == [7, 14, 21, 28, 30]


def test_sigterm_saves_a_checkpoint_and_resume_matches(tmp_path):
    full_policy, full = _train(tmp_path / "full")
    _, cut = _train(tmp_path / "cut", signal_at=12)
    assert cut.preempted and cut.step == 12
    assert last_checkpoint(tmp_path / "cut/checkpoints").step == 12
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handler removed again
    resumed_policy, resumed = _train(tmp_path / "cut", resume=True)
    assert full.losses[12:] == resumed.losses
    assert all(
        torch.equal(a, b) for a, b in zip(full_policy.parameters(), resumed_policy.parameters(), strict=True)
    )


def test_only_trainable_parameters_change(tmp_path):
    torch.manual_seed(0)
    policy = SmallPolicy()
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    train_loop(policy, policy.trainable(), ArrayLoader(), _cfg(tmp_path, steps=5), tmp_path, progress=False)
    after = policy.state_dict()
    assert torch.equal(before["frozen.weight"], after["frozen.weight"])
    assert torch.equal(before["frozen.bias"], after["frozen.bias"])
    assert not torch.equal(before["enc.weight"], after["enc.weight"])


def test_checkpoint_write_is_atomic(tmp_path):
    root = tmp_path / "checkpoints"
    save_checkpoint(root, 3, {"w": torch.ones(2)}, {"method": "x"}, {"step": 3})
    save_checkpoint(root, 3, {"w": torch.zeros(2)}, {"method": "x"}, {"step": 3})  # same step again
    (root / "000005").mkdir()  # a torn folder under a final name (e.g. a bad copy)
    (root / "000005" / "model.safetensors").write_bytes(b"garbage")
    (root / "000005" / "training_state.pt").write_bytes(b"garbage")
    ck = last_checkpoint(root)
    assert ck.step == 3 and torch.equal(ck.load_weights()["w"], torch.zeros(2))
    assert ck.metadata()["method"] == "x"
    assert not list(root.glob(".tmp-*"))


def test_background_batches_report_the_position_of_the_batches_handed_out():
    import time

    from pvi_pipeline.training.prefetch import BackgroundBatches

    bg = BackgroundBatches(ArrayLoader(), depth=3)
    got = [next(bg) for _ in range(3)]
    time.sleep(0.2)  # the thread has run ahead by `depth` batches by now
    assert bg.loader.state_dict() != bg.state_dict() == {"epoch": 0, "pos": 24}
    fresh = ArrayLoader()
    fresh.load_state_dict(bg.state_dict())
    after = next(iter(fresh))
    assert all(torch.equal(after[k], v) for k, v in next(bg).items())  # resume continues exactly there
    plain = _take(ArrayLoader(), 3)  # the same batches, in the same order, as without the thread
    assert all(torch.equal(a[keys.B_STATE], b[keys.B_STATE]) for a, b in zip(got, plain, strict=True))
    bg.close()
    with pytest.raises(RuntimeError, match="before the first batch"):
        bg.load_state_dict({"epoch": 0, "pos": 0})


def _take(loader, n):
    it = iter(loader)
    return [next(it) for _ in range(n)]
