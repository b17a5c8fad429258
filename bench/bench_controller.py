"""What the flow-matching head needs to be a precise controller: a fast low-dim test bench.

Trains the real tiny `FlowMatchingActionHead` on scripted-expert episodes recorded without
rendering (proprio + `observation.environment_state`, no images, one zero VL token), then runs
it closed loop in the same MuJoCo env on held-out seeds. It isolates control from perception:
the same head, recipe and chunk execution as `pvi-pipeline train` / `eval`, minutes per variant.

    python bench/bench_controller.py --task press_button --demos 100 --steps 6000 --rollouts 50
    python bench/bench_controller.py ... --no-env-state     # proprio only (the phase/position gap)
    python bench/bench_controller.py ... --ensemble 0.1     # ACT temporal ensembling, plan every step

Prints one JSON line per run (settings, final loss, successes / rollouts with the Wilson interval,
wall time of each stage); `--log FILE` appends it there as well.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch
from transformers import get_cosine_schedule_with_warmup

from pvi_pipeline.data.stats import compute_stats, normalize, unnormalize
from pvi_pipeline.data.windows import action_chunk
from pvi_pipeline.evaluation.wilson import wilson_interval
from pvi_pipeline.models.action_head import FlowMatchingActionHead
from pvi_pipeline.models.config import ActionHeadConfig
from pvi_pipeline.schemas import keys
from pvi_pipeline.sim import make_env, make_expert

HORIZON = keys.ACTION_HORIZON
EVAL_SEED0 = 100_000  # held-out seeds, far from the demo seeds 0..N-1


def record_demos(task: str, n: int, seed0: int = 0) -> list[dict]:
    """Successful expert episodes (state, env state, action), unrendered."""
    env = make_env(task, render=False)
    expert = make_expert(task, env)
    episodes, seed = [], seed0
    while len(episodes) < n:
        obs = env.reset(seed)
        states, envs, actions = [], [], []
        for _ in range(env.max_steps):
            action = expert.act(obs)
            states.append(obs["state"])
            envs.append(obs["environment_state"])
            actions.append(action)
            obs = env.step(action, render=False)
        if env.success():
            episodes.append({"state": np.stack(states), "env": np.stack(envs), "action": np.stack(actions)})
        seed += 1
    return episodes


def make_samples(episodes: list[dict], use_env: bool, relative: bool) -> dict[str, np.ndarray]:
    state = np.concatenate([e["state"] for e in episodes])
    env = np.concatenate([e["env"] for e in episodes])
    chunks, masks = [], []
    for e in episodes:
        for t in range(len(e["action"])):
            chunk, mask = action_chunk(e["action"], t, HORIZON)
            if relative:  # joint targets relative to the current joints (grippers stay absolute)
                chunk = chunk - _rel_base(e["state"][t])
            chunks.append(chunk)
            masks.append(mask)
    out = {"state": state, "action": np.stack(chunks), "mask": np.stack(masks)}
    if use_env:
        out["env"] = env
    return out


def _rel_base(state: np.ndarray) -> np.ndarray:
    base = np.asarray(state, dtype=np.float32).copy()
    base[[6, 13]] = 0.0
    return base


class Normalizer:
    def __init__(self, samples: dict[str, np.ndarray]):
        a = samples["action"][samples["mask"]]
        self.stats = {"state": compute_stats(samples["state"]), "action": compute_stats(a)}
        if "env" in samples:
            self.stats["env"] = compute_stats(samples["env"])

    def inputs(self, state, env) -> np.ndarray:
        parts = [normalize(state, self.stats["state"])]
        if env is not None and "env" in self.stats:
            parts.append(normalize(env, self.stats["env"]))
        return np.concatenate(parts, axis=-1).astype(np.float32)


def build_head(state_dim: int, width: int, layers: int, seed: int) -> FlowMatchingActionHead:
    torch.manual_seed(seed)
    overrides = {"state_dim": state_dim}
    if width != 64:
        heads = width // 16
        overrides.update(
            hidden_size=width, input_embedding_dim=width, backbone_embedding_dim=64,
            num_attention_heads=heads, attention_head_dim=16,
        )  # fmt: skip
    if layers != 4:
        overrides["num_layers"] = layers
    return FlowMatchingActionHead(ActionHeadConfig.preset("tiny", **overrides))


def train(head, samples, norm: Normalizer, steps: int, batch: int, lr: float, seed: int) -> float:
    x = torch.as_tensor(norm.inputs(samples["state"], samples.get("env")))
    y = torch.as_tensor(normalize(samples["action"], norm.stats["action"]).astype(np.float32))
    m = torch.as_tensor(samples["mask"])
    vl = torch.zeros(batch, 1, head.cfg.backbone_embedding_dim)
    opt = torch.optim.AdamW(head.parameters(), lr=lr, betas=(0.95, 0.999), weight_decay=1e-5)
    warm = math.ceil(0.05 * steps)
    sched = get_cosine_schedule_with_warmup(opt, warm, steps)  # train's schedule (training/optim.py)
    gen = torch.Generator().manual_seed(seed)
    losses = []
    head.train()
    for _ in range(steps):
        idx = torch.randint(0, len(x), (batch,), generator=gen)
        b = {keys.B_STATE: x[idx], keys.B_ACTION: y[idx], keys.B_ACTION_MASK: m[idx], keys.B_VL_EMBS: vl}
        loss, _ = head.loss(b, generator=gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(head.parameters(), 1.0)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    head.eval()
    return float(np.mean(losses[-100:]))


@torch.no_grad()
def plan(head, norm, obs, relative, gen) -> np.ndarray:
    env = obs["environment_state"][None] if "env" in norm.stats else None
    x = torch.as_tensor(norm.inputs(obs["state"][None], env))
    b = {keys.B_STATE: x, keys.B_VL_EMBS: torch.zeros(1, 1, head.cfg.backbone_embedding_dim)}
    chunk = unnormalize(head.sample(b, generator=gen)[0].numpy(), norm.stats["action"])
    if relative:
        chunk = chunk + _rel_base(obs["state"])
    return chunk


def rollout(head, norm, task, seed, action_steps, ensemble, relative) -> bool:
    env = make_env(task, render=False)
    obs = env.reset(seed)
    gen = torch.Generator().manual_seed(seed)
    queue: list[np.ndarray] = []
    plans: list[tuple[int, np.ndarray]] = []  # (start step, chunk) for temporal ensembling
    for t in range(env.max_steps):
        if ensemble is not None:
            plans.append((t, plan(head, norm, obs, relative, gen)))
            plans = [(s, c) for s, c in plans if t - s < HORIZON]
            acts = np.stack([c[t - s] for s, c in plans])  # oldest first
            w = np.exp(-ensemble * np.arange(len(acts)))  # ACT: w_i = exp(-m i), i = 0 oldest
            action = (w[:, None] * acts).sum(0) / w.sum()
        else:
            if not queue:
                queue = list(plan(head, norm, obs, relative, gen)[:action_steps])
            action = queue.pop(0)
        obs = env.step(action, render=False)
        if env.success():
            return True
    return False


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="press_button")
    ap.add_argument("--demos", type=int, default=100)
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--layers", type=int, default=4)
    ap.add_argument("--rollouts", type=int, default=50)
    ap.add_argument(
        "--exec",
        default="8",
        help="chunk execution modes to evaluate, comma separated: N (run the "
        "first N actions of each chunk) or eM (ACT temporal ensembling with m = M, plan every step)",
    )
    ap.add_argument("--relative", action="store_true", help="joint targets relative to current joints")
    ap.add_argument("--no-env-state", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--log", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    t0 = time.perf_counter()
    episodes = record_demos(args.task, args.demos)
    t_demos = time.perf_counter() - t0
    samples = make_samples(episodes, use_env=not args.no_env_state, relative=args.relative)
    norm = Normalizer(samples)
    state_dim = samples["state"].shape[1] + (samples["env"].shape[1] if "env" in samples else 0)
    head = build_head(state_dim, args.width, args.layers, args.seed)
    t0 = time.perf_counter()
    loss = train(head, samples, norm, args.steps, args.batch, args.lr, args.seed)
    t_train = time.perf_counter() - t0
    for mode in args.exec.split(","):
        action_steps = None if mode.startswith("e") else int(mode)
        ensemble = float(mode[1:]) if mode.startswith("e") else None
        t0 = time.perf_counter()
        wins = sum(
            rollout(head, norm, args.task, EVAL_SEED0 + i, action_steps, ensemble, args.relative)
            for i in range(args.rollouts)
        )
        t_eval = time.perf_counter() - t0
        lo, hi = wilson_interval(wins, args.rollouts)
        row = {
            **{k: v for k, v in vars(args).items() if k not in ("log", "threads")},
            "exec": mode,
            "loss": round(loss, 5),
            "success": f"{wins}/{args.rollouts}",
            "wilson95": [round(lo, 3), round(hi, 3)],
            "wall_s": {"demos": round(t_demos, 1), "train": round(t_train, 1), "eval": round(t_eval, 1)},
        }
        line = json.dumps(row)
        print(line, flush=True)
        if args.log:
            with open(args.log, "a") as f:
                f.write(line + "\n")


if __name__ == "__main__":
    main()
