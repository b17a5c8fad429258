"""pvi-pipeline: Plug-in Visual Injection (PVI) for VLA action experts.

Stages: demos -> extract (frozen features into a Zarr cache) -> train -> eval -> report.
"""

__version__ = "0.1.0"
