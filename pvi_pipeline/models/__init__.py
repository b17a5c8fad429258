"""Action head (GR00T N1.5 layout), injection methods, parameter breakdown. Torch only."""

from pvi_pipeline.models.action_head import FlowMatchingActionHead, HeadContext
from pvi_pipeline.models.checkpoint import base_identity, load_groot_action_head
from pvi_pipeline.models.config import ActionHeadConfig
from pvi_pipeline.models.injection import InjectionMethod, list_methods, make_method, zero_module
from pvi_pipeline.models.params import param_breakdown

__all__ = [
    "ActionHeadConfig",
    "FlowMatchingActionHead",
    "HeadContext",
    "InjectionMethod",
    "base_identity",
    "list_methods",
    "load_groot_action_head",
    "make_method",
    "param_breakdown",
    "zero_module",
]
