"""Training from the feature cache: run directories, checkpoints, exact resume, data parallel.

    pvi-pipeline train --cache caches/demo --method base --out runs/base --steps 2000
    pvi-pipeline train --cache caches/demo --method pvi --init runs/base --aux vjepa2 --out runs/pvi
    torchrun --nproc-per-node 2 -m pvi_pipeline train --cache caches/demo --method pvi ...

`load_run(run_dir, device)` (in `training.run`) rebuilds a trained policy for evaluation.
"""
