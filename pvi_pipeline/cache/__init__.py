"""Zarr feature store, work-unit ledger, extraction of one episode, and the streaming loader.

from pvi_pipeline.cache import CacheStore, CacheLoader, extract_episode_features, store_status
"""

from pvi_pipeline.cache.features import extract_episode_features
from pvi_pipeline.cache.ledger import Lease, Ledger
from pvi_pipeline.cache.loader import CacheLoader, to_torch
from pvi_pipeline.cache.status import store_status
from pvi_pipeline.cache.store import CacheStore, LeaseLost

__all__ = [
    "CacheLoader",
    "CacheStore",
    "Lease",
    "LeaseLost",
    "Ledger",
    "extract_episode_features",
    "store_status",
    "to_torch",
]
