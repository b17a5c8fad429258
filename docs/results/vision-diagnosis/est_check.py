"""The head's environment-state estimate at t = 0 (and mid-approach, t = 40 under the expert) vs the truth, per side."""

import sys

import numpy as np
import torch

from pvi_pipeline.cache.store import CacheStore
from pvi_pipeline.data.stats import unnormalize
from pvi_pipeline.evaluation.runtime import RunPolicy
from pvi_pipeline.schemas import keys
from pvi_pipeline.sim import make_env, make_expert

run, cache, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
pol = RunPolicy.from_run(run, action_steps=4, ensemble=0.01)
head = pol.policy
stats = CacheStore.open(cache).stats["environment_state"]
env = make_env("press_button", image_size=(96, 128))
err = {"left": [], "right": []}
for k in range(n):
    seed = 2**30 + 100000 + k
    obs = env.reset(seed)
    pol.reset(env, "press_button", seed)
    expert = make_expert("press_button", env)
    row = []
    for t in range(41):
        if t in (0, 40):
            b = pol.batch(obs, pol.history.append(obs["images"]))
            with torch.no_grad():
                m = b[keys.B_VL_MASK]
                est = head.env_estimator(head.process_vl(b[keys.B_VL_EMBS], None, m), m)[0].numpy()
            est = unnormalize(est, stats)
            row.append(100 * (est[:2] - obs["environment_state"][:2]))
        else:
            pol.history.append(obs["images"])
        obs = env.step(expert.act(obs) if hasattr(expert, "act") else expert(obs))
    arm = env.task.instructed_arm()
    err[arm].append(row)
    print(
        f"seed {k} {arm:5s} est-true xy (cm) t=0 {np.round(row[0], 1)}  t=40 {np.round(row[1], 1)}",
        flush=True,
    )
for a, e in err.items():
    e = np.abs(np.array(e))
    print(a, "mean |err| cm  t=0", e[:, 0].mean(0).round(2), " t=40", e[:, 1].mean(0).round(2))
