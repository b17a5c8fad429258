"""The training state (optimizer, scheduler, RNG states, loader position) as tensors + JSON.

    tree, tensors = encode(state)     # JSON-able tree, {name: tensor}
    state = decode(tree, tensors)     # the same Python values back, bit for bit

Checkpoints store `tensors` in a safetensors file and `tree` as JSON in its metadata, so loading
a checkpoint never unpickles anything: a file from a shared run folder cannot run code. Torch
tensors are stored as they are, numpy arrays (numpy's RNG key) as their raw bytes in uint8
tensors. Tuples and dicts with non-string keys are tagged, because `random.setstate` needs
tuples and the optimizer's state is keyed by int parameter ids.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

TENSOR, NDARRAY, TUPLE, ITEMS = "__tensor__", "__ndarray__", "__tuple__", "__items__"
_TAGS = (TENSOR, NDARRAY, TUPLE, ITEMS)


def encode(obj: Any) -> tuple[Any, dict[str, torch.Tensor]]:
    """(JSON-able tree, tensors by name) for `obj`; TypeError for a value JSON cannot hold."""
    tensors: dict[str, torch.Tensor] = {}

    def walk(x: Any) -> Any:
        if isinstance(x, torch.Tensor):
            name = f"t{len(tensors)}"
            tensors[name] = x.detach().to("cpu").contiguous()
            return {TENSOR: name}
        if isinstance(x, np.ndarray):
            name = f"t{len(tensors)}"
            raw = np.ascontiguousarray(x).reshape(-1).view(np.uint8).copy()
            tensors[name] = torch.from_numpy(raw)
            return {NDARRAY: name, "dtype": x.dtype.str, "shape": list(x.shape)}
        if isinstance(x, tuple):
            return {TUPLE: [walk(v) for v in x]}
        if isinstance(x, list):
            return [walk(v) for v in x]
        if isinstance(x, dict):
            if all(isinstance(k, str) and k not in _TAGS for k in x):
                return {k: walk(v) for k, v in x.items()}
            return {ITEMS: [[walk(k), walk(v)] for k, v in x.items()]}
        if isinstance(x, np.generic):
            return x.item()
        if x is None or isinstance(x, bool | int | float | str):
            return x
        raise TypeError(f"training state: a {type(x).__name__} cannot be stored without pickle")

    return walk(obj), tensors


def decode(tree: Any, tensors: dict[str, torch.Tensor]) -> Any:
    """The inverse of `encode`. KeyError / ValueError for a tree that does not fit `tensors`."""

    def walk(x: Any) -> Any:
        if isinstance(x, list):
            return [walk(v) for v in x]
        if not isinstance(x, dict):
            return x
        if TENSOR in x:
            return tensors[x[TENSOR]]
        if NDARRAY in x:
            raw = tensors[x[NDARRAY]].numpy().tobytes()
            return np.frombuffer(raw, dtype=np.dtype(x["dtype"])).reshape(x["shape"]).copy()
        if TUPLE in x:
            return tuple(walk(v) for v in x[TUPLE])
        if ITEMS in x:
            return {_hashable(walk(k)): walk(v) for k, v in x[ITEMS]}
        return {k: walk(v) for k, v in x.items()}

    return walk(tree)


def _hashable(key: Any) -> Any:
    if isinstance(key, list | dict):
        raise ValueError(f"training state: dict key {key!r} is not hashable")
    return key
