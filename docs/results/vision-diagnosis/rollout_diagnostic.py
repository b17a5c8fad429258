"""Why do vision-base rollouts fail? Per rollout: the instructed TCP's xy error to the cap at its
lowest point, lowest TCP height above the cap top, max depth, whether it latched."""

import json
import sys

import numpy as np

from pvi_pipeline.evaluation.runtime import RunPolicy
from pvi_pipeline.sim import make_env
from pvi_pipeline.sim.scene import tcp_site
from pvi_pipeline.sim.tasks import buttons

run, n, first = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]) if len(sys.argv) > 3 else 0
pol = RunPolicy.from_run(run, action_steps=4, ensemble=0.01)
env = make_env("press_button", image_size=(96, 128))
rows = []
for k in range(first, first + n):
    seed = 2**30 + 100000 + k
    obs = env.reset(seed)
    pol.reset(env, "press_button", seed)
    arm = env.task.instructed_arm()
    cap = env.data.body("button_cap").xpos.copy()
    top = buttons.cap_top_z()
    best = (9.0, None, None)
    maxd = 0.0
    minxy = 9.0
    success = False
    oz = 9.0
    for t in range(env.max_steps):
        obs = env.step(np.asarray(pol.act(obs), np.float32))
        p = env.data.site(tcp_site(arm)).xpos
        xy = float(np.hypot(*(p[:2] - cap[:2])))
        z = float(p[2] - top)
        if z < best[0]:
            best = (z, xy, t)
        if z < 0.05:
            minxy = min(minxy, xy)
        oz = min(oz, float(env.data.site(tcp_site("left" if arm == "right" else "right")).xpos[2] - top))
        maxd = max(maxd, buttons.depth(env.data, "button"))
        if env.success():
            success = True
            break
    other = "left" if arm == "right" else "right"
    rows.append(
        dict(
            other_low_z_cm=round(100 * oz, 1),
            seed=k,
            arm=arm,
            success=success,
            low_z_cm=round(100 * best[0], 1),
            xy_at_low_cm=round(100 * best[1], 1),
            t_low=best[2],
            minxy_below5cm_cm=round(100 * minxy, 1),
            max_depth_mm=round(1000 * maxd, 1),
            latched=env.task.press.pressed_at is not None,
            steps=t + 1,
        )
    )
    print(json.dumps(rows[-1]), flush=True)
