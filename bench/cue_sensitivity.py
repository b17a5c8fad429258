"""Does a trained policy's action chunk depend on cued_pick's cue where the side is decided?

Teacher-forced, on a cache of expert demos (the training cache, or one extracted from demos of
other seeds to see whether it generalizes): the demo seeds come in counterbalanced pairs (episodes
2k and 2k+1: one cube layout, opposite cues), so at the same anchor step of a pair the robot
state, the environment state and the current frame are identical before the arms move, and only
the aux window (the remembered lamp) differs. For every pair and anchor step in [--lo, --hi):

- own closer: the chunk sampled for episode e is closer (mean sq., normalized) to e's own expert
  chunk than to its partner's: 50 % = the policy ignores the cue, 100 % = it always follows it;
- aux swap: how much the sampled chunk moves when e's aux tokens are replaced by its partner's
  (same noise); 0 = the branch does not read the cue at all, compared with zeroing the aux
  tokens (how much the branch reads the aux window for anything).

    python bench/cue_sensitivity.py --run RUN --cache CACHE.zarr [--lo 88 --hi 101]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from pvi_pipeline.cache.loader import CacheLoader
from pvi_pipeline.schemas import keys
from pvi_pipeline.training.run import load_run


def renormalize(ram: dict, cache_stats: dict, run_stats: dict) -> None:
    """A held-out cache (demos of other seeds) has its own min/max: feed the policy its inputs
    and compare its outputs in the normalization it was trained with."""
    from pvi_pipeline.data.stats import normalize, unnormalize

    for name in ("state", "action", "environment_state"):
        if name in ram and name in run_stats:
            ram[name] = normalize(unnormalize(ram[name], cache_stats[name]), run_stats[name]).astype(
                "float32"
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--cache", required=True)
    ap.add_argument("--lo", type=int, default=88)
    ap.add_argument("--hi", type=int, default=101)
    ap.add_argument("--sample-steps", type=int, default=4)
    args = ap.parse_args()
    torch.manual_seed(0)
    run = load_run(args.run, device="cpu")
    aux = list(run.config.get("aux") or [])
    low_dim = bool(run.config["head"].get("env_state_dim", 0))
    loader = CacheLoader(args.cache, aux=aux, batch_size=1, env_state=low_dim)
    ram = loader.sources[0].ram
    renormalize(ram, loader.sources[0].store.stats, run.stats)
    where = {
        (int(e), int(f)): i
        for i, (e, f) in enumerate(zip(ram["episode_index"], ram["frame_index"], strict=True))
    }

    def chunk(batch: dict, seed: int) -> np.ndarray:
        g = torch.Generator().manual_seed(seed)
        return run.policy.sample(batch, steps=args.sample_steps, generator=g)[0].float().numpy()

    own_closer, swap, zero = [], [], []
    for e in range(0, int(ram["episode_index"].max()), 2):
        for f in range(args.lo, args.hi):
            if (e, f) not in where or (e + 1, f) not in where:
                continue
            pair = (where[(e, f)], where[(e + 1, f)])
            batches = {i: loader.read_batch([(0, i)]) for i in pair}  # each sample read once
            for i, j in (pair, pair[::-1]):
                mine, other = batches[i], batches[j]
                seed = 1000 * e + f
                pred = chunk(mine, seed)
                mask = ram["action_mask"][i]
                d_own = ((pred - ram["action"][i]) ** 2)[mask].mean()
                d_other = ((pred - ram["action"][j]) ** 2)[mask].mean()
                own_closer.append(d_own < d_other)
                if aux:
                    swapped = mine | {keys.B_AUX: other[keys.B_AUX]}
                    zeroed = mine | {
                        keys.B_AUX: {n: torch.zeros_like(t) for n, t in mine[keys.B_AUX].items()}
                    }
                    swap.append(np.abs(chunk(swapped, seed) - pred).max())
                    zero.append(np.abs(chunk(zeroed, seed) - pred).max())
    n = len(own_closer)
    pairs = len({int(ram["episode_index"][i]) // 2 for i in where.values()})
    print(f"{args.run}: {n} samples (both episodes of {pairs} pairs, anchors in [{args.lo}, {args.hi}))")
    print(
        f"  own closer      {np.mean(own_closer):.2f} ({int(np.sum(own_closer))}/{n}; 0.50 = ignores the cue)"
    )
    if aux:
        print(f"  aux swap        max |chunk change| mean {np.mean(swap):.4f} (partner's aux window)")
        print(f"  aux zeroed      max |chunk change| mean {np.mean(zero):.4f} (for contrast)")


if __name__ == "__main__":
    main()
