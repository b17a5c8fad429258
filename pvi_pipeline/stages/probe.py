"""`pvi-pipeline probe`: do the cached features carry what the policy needs?

    pvi-pipeline probe --cache cache/demos.zarr --target box.x
    pvi-pipeline probe --cache cache/demos.zarr --target button.y --feature vjepa2 --max-samples 3000

Fits a ridge regression from each cached feature's flattened tokens to one field of
`observation.environment_state` and prints its R^2 and RMSE on held-out episodes, with a
mean-pooled row per feature and the robot joints for contrast. Cheap (seconds to minutes on a
CPU), so it answers the question before any training is spent. Writes nothing.
"""

from __future__ import annotations

from pathlib import Path

import typer


def command(
    cache: Path = typer.Option(..., "--cache", help="Feature cache store (extract --out)."),
    target: str = typer.Option(
        ..., "--target", help="A field of observation.environment_state (e.g. box.x) or its index."
    ),
    feature: list[str] = typer.Option(
        None,
        "--feature",
        help="Cached feature to probe: vjepa2, dinov2, vl_embs (repeatable; default: every encoder "
        "and the VLM).",
    ),
    max_samples: int = typer.Option(
        1500, "--max-samples", min=20, help="Samples drawn (seeded) from the cache."
    ),
    folds: int = typer.Option(5, "--folds", min=2, help="Cross-validation folds, split by episode."),
    seed: int = typer.Option(0, "--seed", help="Seed of the sample draw and the folds."),
) -> None:
    """Linear probe: R^2 of each cached feature for an object-state target, on held-out episodes."""
    from pvi_pipeline.cache.probe import format_probe, probe_cache
    from pvi_pipeline.encoders.names import feature_name

    features = list(dict.fromkeys(feature_name(f, "--feature") for f in feature or []))  # preset names warn
    result = probe_cache(cache, target, features, max_samples=max_samples, folds=folds, seed=seed)
    typer.echo(format_probe(result))
