"""`pvi-pipeline probe` on a real store whose target is (or is not) linear in the cached tokens."""

from __future__ import annotations

import numpy as np
import pytest

from pvi_pipeline.cache.probe import probe_cache
from pvi_pipeline.cache.store import CacheStore
from pvi_pipeline.cache.synthetic import (
    make_synthetic_store,
    synthetic_arrays,
    synthetic_layout,
    synthetic_units,
)
from pvi_pipeline.errors import UserError


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """12 episodes; environment_state[0] is a fixed linear map of the flattened vjepa2 tokens (so
    position in the token order matters), environment_state[1] is independent noise."""
    episodes = 8
    layout = synthetic_layout(aux={"vjepa2": ((12, 8), "float32")}, num_episodes=episodes, env_state_dim=2)
    units = synthetic_units(episodes, [20] * episodes)
    stats = {k: {"min": [-2.0], "max": [2.0]} for k in ("state", "action", "environment_state")}
    store = CacheStore.create(tmp_path_factory.mktemp("probe") / "c.zarr", layout, stats, units)
    w = np.random.default_rng(7).standard_normal(12 * 8)
    for u in units:
        arrays = synthetic_arrays(layout, u, seed=1)
        flat = arrays["vjepa2"].reshape(len(arrays["vjepa2"]), -1)
        arrays["environment_state"][:, 0] = flat @ w / 10
        store.write_unit(u, arrays)
    store.rebuild_manifest()
    return store


def _r2(result, feature, readout):
    (row,) = [r for r in result.rows if r.feature == feature and r.readout == readout]
    return row.r2


def test_a_linear_target_is_recovered_from_flattened_tokens_only(store):
    result = probe_cache(store.path, "0", max_samples=160)
    assert result.samples == 160 and result.episodes == 8
    assert _r2(result, "vjepa2", "flattened") > 0.95
    assert _r2(result, "vjepa2", "mean-pooled") < 0.5  # pooling loses the token order
    assert _r2(result, "vl_embs", "flattened") < 0.3  # independent random tokens
    assert _r2(result, "state", "joints") < 0.3


def test_noise_is_not_predicted_out_of_sample(store):
    result = probe_cache(store.path, "1", features=["vjepa2"], max_samples=160)
    assert _r2(result, "vjepa2", "flattened") < 0.2


def test_clear_errors(store, tmp_path):
    with pytest.raises(UserError, match="not a field of environment_state"):
        probe_cache(store.path, "box.x")
    with pytest.raises(UserError, match="not cached"):
        probe_cache(store.path, "0", features=["dinov2"])
    plain = make_synthetic_store(tmp_path / "plain.zarr")
    with pytest.raises(UserError, match="has no .environment_state."):
        probe_cache(plain.path, "0")
