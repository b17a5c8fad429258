"""At t = 0, which arm does the vision base's first chunk move, over 8 sampler noises per layout?"""

import sys

import numpy as np
import torch

from pvi_pipeline.evaluation.runtime import RunPolicy
from pvi_pipeline.sim import make_env

run, n = sys.argv[1], int(sys.argv[2])
pol = RunPolicy.from_run(run, action_steps=4, ensemble=0.01)
env = make_env("press_button", image_size=(96, 128))
LEFT, RIGHT = slice(0, 6), slice(7, 13)  # arm joints (grippers 6, 13 left out)
tot = []
for k in range(n):
    seed = (2**30 + 100000 + k) if len(sys.argv) < 4 else k
    obs = env.reset(seed)
    pol.reset(env, "press_button", seed)
    pol.history.append(obs["images"])
    arm = env.task.instructed_arm()
    picks = []
    mags = []
    for noise in range(8):
        pol.generator = torch.Generator().manual_seed(noise)
        c = pol.plan(obs, 0, full=True)
        dl = np.abs(c[-1, LEFT] - obs["state"][LEFT]).sum()
        dr = np.abs(c[-1, RIGHT] - obs["state"][RIGHT]).sum()
        picks.append("left" if dl > dr else "right")
        mags.append(max(dl, dr))
    ok = sum(p == arm for p in picks) / 8
    tot.append(ok)
    print(
        f"seed {k}: instructed {arm:5s} first chunk picks it {ok:.2f}  |moving arm| {np.mean(mags):.3f} rad",
        flush=True,
    )
print("mean", np.mean(tot))
