"""Is the button's side decodable from the cached tokens at an episode's first frames?

The project's probe (`pvi_pipeline.cache.probe`: the same reader, ridge and episode folds as
`pvi-pipeline probe`) predicts button.x out of fold; the side is the prediction's sign."""

import sys

import numpy as np

from pvi_pipeline.cache.probe import cross_validated_predictions, read_samples
from pvi_pipeline.cache.store import CacheStore

store = CacheStore.open(sys.argv[1])
manifest = store.manifest()
frames = manifest.column("frame_index").to_numpy()
episodes = manifest.column("episode_index").to_numpy()
units = np.asarray(manifest.column("unit").to_pylist())
rows = manifest.column("sample").to_numpy()
features = [f for f in ("vl_embs", "dinov2", "vjepa2") if f in store.layout.features]
for last in (0, 8, 20, 60):
    pick = np.flatnonzero(frames <= last)
    data, order = read_samples(store, [*features, "environment_state"], units[pick], rows[pick])
    groups = episodes[pick][order]
    x_true = data["environment_state"][:, 0].astype(np.float64)
    for f in features:
        pred = cross_validated_predictions(data[f], x_true, groups, folds=5, seed=0)
        accuracy = float(np.mean(np.sign(pred) == np.sign(x_true)))
        print(f"frames <= {last:3d} ({len(pick)} samples) {f:8s}: side accuracy {accuracy:.3f}", flush=True)
