"""The same first-chunk side test on the cached frame-0 windows of training episodes, and the
online features of the same frame beside the cached ones."""

import sys

import numpy as np
import torch

from pvi_pipeline.cache.store import CacheStore
from pvi_pipeline.data.stats import normalize, unnormalize
from pvi_pipeline.evaluation.runtime import RunPolicy, online_features
from pvi_pipeline.schemas import keys
from pvi_pipeline.sim import make_env

run, cache, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
pol = RunPolicy.from_run(run, action_steps=4, ensemble=0.01)
cs = CacheStore.open(cache)
env = make_env("press_button", image_size=(96, 128))
LEFT, RIGHT = slice(0, 6), slice(7, 13)
for u in cs.units()[:n]:
    d = cs.read_unit(u.id)
    arm = "left" if d["environment_state"][0, 0] < 0 else "right"
    st = torch.as_tensor(normalize(d["state"][:1], pol.stats["state"]).astype(np.float32))
    batch = {
        keys.B_STATE: st,
        keys.B_EMBODIMENT: torch.zeros(1, dtype=torch.long),
        keys.B_VL_EMBS: torch.as_tensor(d["vl_embs"][:1]),
        keys.B_VL_MASK: torch.as_tensor(d["vl_mask"][:1]),
        keys.B_AUX: {},
    }
    picks = []
    for noise in range(8):
        c = pol.policy.sample(batch, steps=4, generator=torch.Generator().manual_seed(noise))
        c = unnormalize(c[0].numpy(), pol.stats["action"])
        dl = np.abs(c[-1, LEFT] - d["state"][0, LEFT]).sum()
        dr = np.abs(c[-1, RIGHT] - d["state"][0, RIGHT]).sum()
        picks.append("left" if dl > dr else "right")
    # online features of the same layout's first frame
    seed = int(u.episode_index)  # demo seeds 0..99 = episode index (seed 0 * 100000 + k)
    obs = env.reset(seed)
    pol.reset(env, "press_button", seed)
    t = pol.history.append(obs["images"])
    f = online_features(pol.history, t, pol.encoders, pol.vlm, pol.window, obs["instruction"])
    on = f[keys.B_VL_EMBS][0].numpy()
    off = d["vl_embs"][0]
    print(
        f"ep {u.episode_index}: {arm:5s} cached picks it {sum(p == arm for p in picks) / 8:.2f}; "
        f"online vs cached vl_embs: max |diff| {np.abs(on - off).max():.4f}, rel {np.linalg.norm(on - off) / np.linalg.norm(off):.4f}; "
        f"state diff {np.abs(obs['state'] - d['state'][0]).max():.2e}",
        flush=True,
    )
