"""The stacked layout every federated algorithm works on: S silos' copies of a model as one dict `name ->
Tensor (S, *shape)` (entry `[i]` is silo i's), and the same as one contiguous flat `(S, P)` buffer (what a
transport sends, and what a silo mixes with `ltfed.federated.algorithms.gossip.mix_one`)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

StackedState = dict[str, Tensor]  # name -> (S, *shape)


def stack_states(states: list[dict[str, Tensor]]) -> StackedState:
    """Stack S per-silo state dicts (same names and shapes) into `name -> (S, *shape)`."""
    if not states:
        raise ValueError("stack_states needs at least one state dict, got an empty list")
    names = list(states[0])
    for i, state in enumerate(states[1:], start=1):
        if list(state) != names:
            missing, extra = set(names) - set(state), set(state) - set(names)
            raise ValueError(f"state {i} has different entries than state 0: missing {sorted(missing)}, "
                             f"extra {sorted(extra)}")
    stacked = {}
    for name in names:
        shapes = {tuple(state[name].shape) for state in states}
        if len(shapes) != 1:
            raise ValueError(f"entry {name!r} has different shapes across states: {sorted(shapes)}")
        stacked[name] = torch.stack([state[name].detach() for state in states])
    return stacked


def unstack_state(stacked: StackedState, silo: int) -> dict[str, Tensor]:
    """Silo `silo`'s own state dict `name -> (*shape)` (a copy, safe to load into a module)."""
    return {name: value[silo].clone() for name, value in stacked.items()}


def n_silos_of(stacked: StackedState) -> int:
    """S, the leading dimension shared by every entry."""
    sizes = {value.shape[0] for value in stacked.values()}
    if len(sizes) != 1:
        raise ValueError(f"stacked entries disagree on the number of silos: {sorted(sizes)}")
    return sizes.pop()


def broadcast(global_state: dict[str, Tensor], n_silos: int) -> StackedState:
    """Every silo gets its own copy of `global_state`: `name -> (n_silos, *shape)`.

    Copies, not an `expand` view: optimisers update silos in place and must not alias them.
    """
    return {name: value.detach().unsqueeze(0).repeat(n_silos, *([1] * value.dim()))
            for name, value in global_state.items()}


def is_mixable(value: Tensor) -> bool:
    return value.is_floating_point() or value.is_complex()


@dataclass(frozen=True)
class FlatField:
    """Where one floating-point entry lives in the flat buffer: columns `[offset, offset + numel)`."""

    name: str
    shape: tuple[int, ...]  # per silo, without the leading S
    dtype: torch.dtype
    offset: int
    numel: int


@dataclass(frozen=True)
class FlatSpec:
    """How to turn a `(S, P)` buffer back into a stacked state.

    fields: the floating-point entries, in buffer order.
    kept:   the entries that are not mixed (integer/bool buffers), stacked `(S, *shape)`, as they
            were when flattened; `unflatten` returns them unchanged (silo-wise).
    names:  every entry's name, in the original dict order.
    """

    fields: tuple[FlatField, ...]
    kept: dict[str, Tensor]
    names: tuple[str, ...]

    @property
    def numel(self) -> int:
        """P, the number of columns of the flat buffer."""
        return sum(f.numel for f in self.fields)


def flatten(stacked: StackedState) -> tuple[Tensor, FlatSpec]:
    """All floating-point entries as one contiguous buffer `(S, P)`, plus the spec to undo it.

    The buffer's dtype is the promotion of the entries' dtypes (float32 for a float32 model);
    integer/bool entries are not in the buffer but carried silo-wise in `spec.kept`.
    """
    n = n_silos_of(stacked)
    fields, columns, kept, offset = [], [], {}, 0
    for name, value in stacked.items():
        if not is_mixable(value):
            kept[name] = value
            continue
        numel = value[0].numel() if n else 0
        fields.append(FlatField(name, tuple(value.shape[1:]), value.dtype, offset, numel))
        columns.append(value.reshape(n, numel))
        offset += numel
    if columns:
        dtype = columns[0].dtype
        for column in columns[1:]:
            dtype = torch.promote_types(dtype, column.dtype)
        flat = torch.cat([column.to(dtype) for column in columns], dim=1)
    else:
        flat = torch.zeros(n, 0, device=next(iter(stacked.values())).device if stacked else None)
    return flat, FlatSpec(tuple(fields), kept, tuple(stacked))


def unflatten(flat: Tensor, spec: FlatSpec) -> StackedState:
    """Inverse of `flatten`: `(S, P)` -> `name -> (S, *shape)`, each entry in its own dtype."""
    if flat.dim() != 2 or flat.shape[1] != spec.numel:
        raise ValueError(f"flat buffer must have shape (S, {spec.numel}), got {tuple(flat.shape)}")
    n = flat.shape[0]
    out = {f.name: flat[:, f.offset:f.offset + f.numel].reshape(n, *f.shape).to(f.dtype)
           for f in spec.fields}
    out.update(spec.kept)
    return {name: out[name] for name in spec.names}
