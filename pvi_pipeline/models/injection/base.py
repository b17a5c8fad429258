"""Shared parts of the injection methods: the base class, zero_module, the aux projector.

A method wraps a base FlowMatchingActionHead (`self.head`, whose parameter names stay the N1.5
ones), adds new modules under role prefixes (`aux_projector`, `branch`, `injectors`, ...), and
declares which modules are frozen; everything else trains. The base DiT is never patched: methods
pass residuals / extra context / extra K,V through the DiT's optional forward arguments.

Contract (docs/contracts.md, models/):
    loss, metrics = policy.loss(batch)            # batch: pvi_pipeline.schemas.keys names
    actions = policy.sample(batch, steps=4)       # [B, H, action_dim]
    policy.trainable_named_parameters()           # exactly the method's trainable set
    policy.train()                                # frozen submodules stay in eval mode
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from pvi_pipeline.models.action_head import FlowMatchingActionHead, HeadContext
from pvi_pipeline.models.checkpoint import base_identity
from pvi_pipeline.models.dit import DiT
from pvi_pipeline.schemas import keys


def zero_module(module: nn.Module) -> nn.Module:
    """Zero every parameter of `module` (weights and biases) and return it."""
    for p in module.parameters():
        nn.init.zeros_(p)
    return module


# Token layout of one encoder's cached tokens: views x time slots x patch rows x patch columns,
# row-major in that order (the encoders' encode(): [B·V, T'·H·W] per view, views stacked).
GRID_AXES = ("view", "time", "row", "col")


class AuxPositions(nn.Module):
    """Factorized learned position code of one encoder's tokens: view[V, d] + time[T, d] +
    row[H, d] + col[W, d] (std 0.02), broadcast to the [V, T, H, W] grid and flattened in that
    order, so token (v, t, h, w) at index ((v·T + t)·H + h)·W + w gets view[v] + time[t] + row[h]
    + col[w]. Added to the tokens before the projector's Linear, whose zero init then still hides
    it at step 0. Parameters: (V + T + H + W) · d.
    """

    def __init__(self, grid: Sequence[int], dim: int, *, generator: torch.Generator, std: float = 0.02):
        super().__init__()
        grid = tuple(int(g) for g in grid)
        if len(grid) != len(GRID_AXES) or min(grid) < 1:
            raise ValueError(
                f"an aux token grid is [views, time, rows, cols] of positive sizes, got {list(grid)}"
            )
        self.grid = grid
        device = torch.empty(0).device  # the caller's torch.device scope (meta for params)
        for axis, size in zip(GRID_AXES, grid, strict=True):
            # drawn on the CPU from a private generator: the other modules' seeded init is unchanged
            value = torch.randn(size, dim, generator=generator, device="cpu") * std
            setattr(self, axis, nn.Parameter(value.to(device)))

    @staticmethod
    def num_params(grid: Sequence[int], dim: int) -> int:
        return sum(int(g) for g in grid) * int(dim)

    @property
    def num_tokens(self) -> int:
        return math.prod(self.grid)

    def code(self) -> Tensor:
        """[V·T·H·W, d]: the code of every token, in the encoder's token order."""
        v, t, h, w = self.view, self.time, self.row, self.col
        grid = (
            v[:, None, None, None] + t[None, :, None, None] + h[None, None, :, None] + w[None, None, None, :]
        )
        return grid.reshape(self.num_tokens, -1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.code().to(x.dtype)


class AuxProjector(nn.Module):
    """One Linear(d_E -> out_dim) per aux encoder; tokens of all encoders concatenated on the sequence.

    forward({name: [B, N_name, d_name]}) -> [B, sum N, out_dim], encoders in sorted-name order.

    `grids` ({name: [V, T, H, W]}, optional): a learned position code per encoder (AuxPositions,
    `positions.<name>.{view,time,row,col}`) added to its tokens before the Linear, so the
    cross-attention that reads the projected tokens can tell where each came from. Without it
    the module and its parameter names are the paper's plain projector.
    """

    def __init__(
        self,
        aux_dims: Mapping[str, int],
        out_dim: int,
        *,
        zero: bool,
        grids: Mapping[str, Sequence[int]] | None = None,
        seed: int = 0,
    ):
        super().__init__()
        if not aux_dims:
            raise ValueError("this injection method needs aux_dims, e.g. {'vjepa2': 1408}")
        self.proj = nn.ModuleDict({name: nn.Linear(dim, out_dim) for name, dim in sorted(aux_dims.items())})
        if zero:
            zero_module(self.proj)
        if grids is not None:
            if set(grids) != set(aux_dims):
                raise ValueError(
                    f"aux position grids are given for {sorted(grids)}, the aux encoders are {sorted(aux_dims)}"
                )
            generator = torch.Generator().manual_seed(seed)
            self.positions = nn.ModuleDict(
                {
                    name: AuxPositions(grids[name], dim, generator=generator)
                    for name, dim in sorted(aux_dims.items())
                }
            )

    def forward(self, aux: Mapping[str, Tensor]) -> Tensor:
        missing = sorted(set(self.proj) - set(aux))
        if missing:
            raise KeyError(
                f"batch['aux'] lacks encoder(s) {missing}; it has {sorted(aux)}; the method was built for {sorted(self.proj)}"
            )
        positions = getattr(self, "positions", None)
        tokens = []
        for name, layer in self.proj.items():
            x = aux[name]
            if x.ndim != 3 or x.shape[-1] != layer.in_features:
                raise ValueError(
                    f"batch['aux'][{name!r}] has shape {tuple(x.shape)}; expected [B, N, {layer.in_features}]"
                )
            x = x.to(layer.weight.dtype)
            if positions is not None:
                pos = positions[name]
                if x.shape[1] != pos.num_tokens:
                    raise ValueError(
                        f"batch['aux'][{name!r}] has {x.shape[1]} tokens; the position code was built for "
                        f"the grid [views, time, rows, cols] = {list(pos.grid)} = {pos.num_tokens} tokens"
                    )
                x = pos(x)
            tokens.append(layer(x))
        return torch.cat(tokens, dim=1)


class InjectionMethod(nn.Module):
    """Base class. Subclasses set `name`, build their modules in `build()`, implement `velocity`."""

    name: ClassVar[str] = ""
    registry: ClassVar[dict[str, type[InjectionMethod]]] = {}

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if not cls.name:
            raise TypeError(f"{cls.__name__} must set a registry `name`")
        InjectionMethod.registry[cls.name] = cls

    def __init__(
        self,
        head: FlowMatchingActionHead,
        aux_dims: Mapping[str, int] | None = None,
        *,
        zero_init: bool = True,
        freeze_projector: bool = False,
        gradient_checkpointing: bool = False,
        seed: int = 0,
        aux_grids: Mapping[str, Sequence[int]] | None = None,
    ):
        super().__init__()
        self.head = head
        self.cfg = head.cfg
        self.aux_dims = dict(sorted((aux_dims or {}).items()))
        self.zero_init = zero_init
        self.freeze_projector = freeze_projector
        # {name: [V, T, H, W]}: position-aware aux projector (None: the paper's plain projector)
        self.aux_grids = None if aux_grids is None else {n: [int(g) for g in v] for n, v in aux_grids.items()}
        self.seed = seed
        param = next(head.parameters())
        with _new_module_scope(param.device, seed):
            self.build()
        if self.aux_grids is not None and not isinstance(getattr(self, "aux_projector", None), AuxProjector):
            raise ValueError(
                f"method {self.name!r} has no aux projector, so it takes no aux position grids (aux_grids)"
            )
        self.to(param.dtype)
        self.enable_gradient_checkpointing(gradient_checkpointing)

    # ---- construction -------------------------------------------------------------------------
    def build(self) -> None:
        """Create the method's new modules (the base head's weights are copied in `from_base`)."""

    def copy_from_base(self) -> None:
        """Fill copied submodules from the base head with load_state_dict (default: nothing)."""

    @classmethod
    def from_base(
        cls, head: FlowMatchingActionHead, aux_dims: Mapping[str, int] | None = None, **kwargs: Any
    ) -> InjectionMethod:
        policy = cls(head, aux_dims, **kwargs)
        policy.copy_from_base()
        policy.set_requires_grad()
        policy.train(head.training)
        return policy

    def make_aux_projector(self, out_dim: int, *, zero_when_zero_init: bool) -> AuxProjector:
        # A frozen projector keeps its random init: frozen at zero it would cut the aux features off.
        zero = zero_when_zero_init and self.zero_init and not self.freeze_projector
        return AuxProjector(self.aux_dims, out_dim, zero=zero, grids=self.aux_grids, seed=self.seed)

    def make_branch(self) -> DiT:
        return DiT(self.cfg)

    def make_injectors(self) -> nn.ModuleList:
        """One Linear(D -> D) per DiT block, zero-init unless the ablation asks otherwise."""
        D = self.cfg.inner_dim
        make = (lambda: zero_module(nn.Linear(D, D))) if self.zero_init else (lambda: nn.Linear(D, D))
        return nn.ModuleList([make() for _ in range(self.cfg.num_layers)])

    def copy_dit(self, branch: DiT) -> None:
        """diffusers from_unet style: copy the base DiT into `branch`, submodule by submodule."""
        for name in ("timestep_encoder", "transformer_blocks", "norm_out", "proj_out_1", "proj_out_2"):
            src, dst = getattr(self.head.model, name), getattr(branch, name)
            dst.load_state_dict(src.state_dict(), assign=any(p.is_meta for p in dst.parameters()))

    # ---- trainable set ----------------------------------------------------------------------------
    # The frozen VL stack, and a branch copy's output head, which per-block injection never uses.
    FROZEN_VL_STACK = ("head.vlln", "head.vl_self_attention")
    UNUSED_BRANCH_HEAD = ("branch.proj_out_1", "branch.proj_out_2")

    def frozen_modules(self) -> list[str]:
        """Module paths whose parameters are frozen (and kept in eval mode); everything else trains."""
        if not (self.freeze_projector and hasattr(self, "aux_projector")):
            return []
        # A position code (aux_grids) keeps training under a frozen projector: it is learned input
        # code in front of the projection, not part of W_proj.
        return ["aux_projector.proj"] if self.aux_grids is not None else ["aux_projector"]

    def base_derived_modules(self) -> list[str]:
        """Frozen modules whose weights come from the base head (not stored in a method checkpoint)."""
        return [m for m in self.frozen_modules() if m.startswith("head.") or m.startswith("branch.")]

    def set_requires_grad(self) -> None:
        frozen = self.frozen_modules()
        for name, p in self.named_parameters():
            p.requires_grad_(not _under(name, frozen))

    def train(self, mode: bool = True) -> InjectionMethod:
        super().train(mode)
        for path in self.frozen_modules():
            self.get_submodule(path).eval()
        return self

    def trainable_named_parameters(self) -> list[tuple[str, nn.Parameter]]:
        return [(n, p) for n, p in self.named_parameters() if p.requires_grad]

    def checkpoint_names(self) -> list[str]:
        """Trainable parameters plus frozen new ones (a frozen projector): what a checkpoint stores."""
        base = self.base_derived_modules()
        return [
            n
            for n, p in self.named_parameters()
            if p.requires_grad or not (n.startswith("head.") or _under(n, base))
        ]

    def trainable_state_dict(self) -> dict[str, Tensor]:
        params = dict(self.named_parameters())
        return {n: params[n].detach() for n in self.checkpoint_names()}

    def load_trainable_state_dict(
        self, state_dict: Mapping[str, Tensor], strict: bool = True
    ) -> tuple[list[str], list[str]]:
        """Copy a trainable_state_dict back; strict: keys and shapes must match exactly."""
        names = self.checkpoint_names()
        missing = sorted(set(names) - set(state_dict))
        unexpected = sorted(set(state_dict) - set(names))
        params = dict(self.named_parameters())
        wrong = [
            f"{n}: {tuple(state_dict[n].shape)} vs {tuple(params[n].shape)}"
            for n in names
            if n in state_dict and tuple(state_dict[n].shape) != tuple(params[n].shape)
        ]
        if wrong or (strict and (missing or unexpected)):
            raise ValueError(
                f"{self.name} checkpoint does not match the policy: missing {missing[:8]}, "
                f"unexpected {unexpected[:8]}, wrong shape {wrong[:8]}"
            )
        with torch.no_grad():
            for n in names:
                if n in state_dict:
                    params[n].copy_(state_dict[n])
        return missing, unexpected

    def base_identity(self) -> str:
        """Hash of the base-head weights this method keeps frozen (what a checkpoint does not store)."""
        frozen = {n: p for n, p in self.head.named_parameters() if not p.requires_grad}
        return base_identity(frozen)

    def enable_gradient_checkpointing(self, enabled: bool = True) -> None:
        """Recompute DiT block activations in backward (every DiT in the policy: branch and main)."""
        for module in self.modules():
            if isinstance(module, DiT):
                module.gradient_checkpointing = enabled

    # ---- flow matching ------------------------------------------------------------------------------
    def encode_aux(self, batch: Mapping[str, Any]) -> Any:
        """Per-batch aux-side tensors, computed once and reused by every denoising step."""
        return None

    def velocity(self, ctx: HeadContext, aux: Any, x_t: Tensor, tau: Tensor) -> Tensor:
        raise NotImplementedError

    def batch_aux(self, batch: Mapping[str, Any]) -> Mapping[str, Tensor]:
        aux = batch.get(keys.B_AUX)
        if aux is None:
            raise KeyError(
                f"method {self.name!r} needs batch['{keys.B_AUX}'] with encoder(s) {sorted(self.aux_dims)}"
            )
        return aux

    def loss(self, batch: Mapping[str, Any], **kwargs: Any) -> tuple[Tensor, dict[str, float]]:
        """Masked flow-matching loss; kwargs: generator, noise [B, H, A_max], t [B]."""
        ctx = self.head.encode_context(batch, training=True)
        aux = self.encode_aux(batch)
        return self.head.flow_loss(ctx, lambda x, tau: self.velocity(ctx, aux, x, tau), **kwargs)

    @torch.no_grad()
    def sample(self, batch: Mapping[str, Any], steps: int | None = None, **kwargs: Any) -> Tensor:
        """Euler sampling -> [B, H, action_dim]; kwargs: generator, noise [B, H, A_max]."""
        ctx = self.head.encode_context(batch, training=False)
        aux = self.encode_aux(batch)
        return self.head.flow_sample(
            ctx, lambda x, tau: self.velocity(ctx, aux, x, tau), steps=steps, **kwargs
        )

    def forward(self, batch: Mapping[str, Any], **kwargs: Any) -> tuple[Tensor, dict[str, float]]:
        return self.loss(batch, **kwargs)


def _under(name: str, paths: list[str]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in paths)


@contextlib.contextmanager
def _new_module_scope(device: torch.device, seed: int):
    """New layers built on the head's device with a fixed seed, leaving the global RNG untouched."""
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices), torch.device(device):
        torch.random.default_generator.manual_seed(seed)
        if device.type == "cuda":
            torch.cuda.manual_seed(seed)
        yield
