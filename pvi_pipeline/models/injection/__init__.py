"""Injection methods: one file each, found by name.

    policy = make_method("pvi", head, aux_dims={"vjepa2": 1408})
    list_methods()  # ["none", "pvi", "concat", "controlnet", "referencenet", "controlvla"]
    make_method("pvi", head, aux_dims={"vjepa2": 1408}, aux_grids={"vjepa2": [3, 4, 24, 24]})  # + positions

A new method is one file in this folder (a subclass of InjectionMethod with `name`) plus one line
in METHODS.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping, Sequence
from typing import Any

from pvi_pipeline.models.injection.base import AuxPositions, AuxProjector, InjectionMethod, zero_module

# registry name -> module in this package (imported when first asked for)
METHODS: dict[str, str] = {
    "none": "none",
    "pvi": "pvi",
    "concat": "concat",
    "controlnet": "controlnet",
    "referencenet": "referencenet",
    "controlvla": "controlvla",
}


def list_methods() -> list[str]:
    return list(METHODS)


def get_method_class(name: str) -> type[InjectionMethod]:
    if name not in METHODS:
        raise ValueError(f"unknown injection method {name!r}; known methods: {', '.join(METHODS)}")
    importlib.import_module(f"{__name__}.{METHODS[name]}")
    return InjectionMethod.registry[name]


def make_method(
    name: str,
    head: Any,
    aux_dims: Mapping[str, int] | None = None,
    *,
    zero_init: bool = True,
    freeze_projector: bool = False,
    gradient_checkpointing: bool = False,
    seed: int = 0,
    aux_grids: Mapping[str, Sequence[int]] | None = None,
) -> InjectionMethod:
    """Wrap a base FlowMatchingActionHead with method `name`; the trainable set is applied.

    aux_grids: {encoder: [views, time, rows, cols]} of each aux encoder's tokens: adds a learned
    position code before the aux projector (AuxPositions); None keeps the paper's plain projector.
    """
    cls = get_method_class(name)
    return cls.from_base(
        head,
        aux_dims,
        zero_init=zero_init,
        freeze_projector=freeze_projector,
        gradient_checkpointing=gradient_checkpointing,
        seed=seed,
        aux_grids=aux_grids,
    )


__all__ = [
    "AuxPositions",
    "AuxProjector",
    "InjectionMethod",
    "get_method_class",
    "list_methods",
    "make_method",
    "zero_module",
]
