"""--estimate-env-state runs on any task: the head's object-state estimate at reset (t = 0, objects
at rest) against the sim's truth, on held-out eval seeds 2**30 + SEED + k. Prints the mean |error|
per field and how many seeds are within 1 and 2 cm in xy.

    python est_reset.py RUN CACHE TASK N [SEED]   # CACHE: the run's (its environment_state stats)
"""

import sys

import numpy as np
import torch

from pvi_pipeline.cache.store import CacheStore
from pvi_pipeline.data.stats import unnormalize
from pvi_pipeline.evaluation.runtime import RunPolicy
from pvi_pipeline.schemas import keys
from pvi_pipeline.sim import make_env

run, cache, task, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
seed0 = int(sys.argv[5]) if len(sys.argv) > 5 else 0
pol = RunPolicy.from_run(run, action_steps=4, ensemble=0.01)
head = pol.policy
stats = CacheStore.open(cache).stats["environment_state"]  # an estimating run keeps no env stats
env = make_env(task, image_size=(96, 128))
errs = []
for k in range(n):
    seed = 2**30 + seed0 + k
    obs = env.reset(seed)
    pol.reset(env, task, seed)
    b = pol.batch(obs, pol.history.append(obs["images"]))
    with torch.no_grad():
        m = b[keys.B_VL_MASK].bool()
        vl = head.process_vl(b[keys.B_VL_EMBS], m if head.cfg.use_vl_mask else None, m)
        est = unnormalize(head.env_estimator(vl, m)[0].numpy(), stats)
    e = 100 * (est[:3] - obs["environment_state"][:3])
    errs.append(e)
    print(f"seed {seed} est-true first 3 fields (cm) {np.round(e, 1)}", flush=True)
errs = np.abs(np.array(errs))
xy = np.linalg.norm(errs[:, :2], axis=1)
print(
    f"mean |err| cm {errs.mean(0).round(2)}; xy within 1 cm {int((xy < 1).sum())}/{n}, within 2 cm {int((xy < 2).sum())}/{n}"
)
