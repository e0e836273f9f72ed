"""Decentralised FL (DFL): gossip mixing θ_i ← Σ_j A_ij θ_j per stacked entry (neighbour by neighbour for a
sparse A, one matmul for a dense one), A restricted to the silos present (`mask_consensus`), the schedule of
DPASGD (`eq:skipbatch_DFL`), and how far the silos disagree (`consensus_distance`)."""

from __future__ import annotations

import torch
from ltfed.federated.algorithms.stacking import (
    StackedState,
    flatten,
    is_mixable,
    n_silos_of,
)
from torch import Tensor

MIX_METHODS = ("auto", "neighbours", "matmul")


def mix(stacked: StackedState, A: Tensor, method: str = "auto") -> StackedState:
    """Gossip: θ_i ← Σ_j A_ij θ_j for every silo, per floating-point entry `θ (S, numel)`.

    A's row i holds silo i's weights over its in-neighbours and itself (zero elsewhere); a silo
    with no in-neighbour has row e_i and keeps its model, which is `eq:skipbatch_DFL`'s
    `|N_i^+| > 1` condition. Integer/bool entries keep each silo's own value, and an entry every silo holds
    alike (`held_alike`: the steering statistics, frozen weights, or one tensor broadcast to every silo) is
    returned as it is: a row-stochastic A leaves it unchanged, but in floating point its weighted sum would
    round it a little every round (0.1 mixed over 11 silos is not 0.1). Each entry is mixed in its own dtype
    (A cast to it), without first copying every parameter into `flatten`'s `(S, P)` buffer.

    method (`mix_method`): "neighbours" sums each row's non-zeros neighbour by neighbour (`neighbour_slots`,
    `mix_by_neighbours`), "matmul" takes one matmul `A @ θ` per entry, "auto" the first for a sparse A over
    many silos (a ring, a tree or a matching over Exodus's 79) and the second otherwise (a few silos, a star's
    hub, the complete overlay). The same sums over the same non-zeros (the matmul adds the zeros too and may
    order the terms otherwise, so the two agree to rounding); at 79 silos on a ring the neighbour sums are
    3-4x the matmul's speed.
    """
    n = n_silos_of(stacked)
    if tuple(A.shape) != (n, n):
        raise ValueError(f"consensus matrix must have shape ({n}, {n}) for {n} silos, got {tuple(A.shape)}")
    slots = neighbour_slots(A) if mix_method(A, method) == "neighbours" else None
    mixed, cast = {}, {}
    for name, value in stacked.items():
        if not is_mixable(value) or held_alike(value):
            mixed[name] = value
            continue
        key = (value.dtype, value.device)
        if key not in cast:
            cast[key] = (A.to(dtype=value.dtype, device=value.device) if slots is None else
                         (slots[0].to(value.device), slots[1].to(dtype=value.dtype, device=value.device)))
        rows = value.reshape(n, -1)
        if slots is None:
            mixed[name] = (cast[key] @ rows).reshape(value.shape)
        else:
            mixed[name] = mix_by_neighbours(rows, *cast[key]).reshape(value.shape)
    return mixed


# "auto" mixes neighbour by neighbour when no row of A has more than S / this many non-zeros: below that a dense
# matmul is as fast (`benchmarks/federated_rounds.py` times both ways at each silo count).
SPARSE_MIX_MIN_SILOS_PER_NEIGHBOUR = 12
# Columns of (S, P) mixed per pass on the CPU: S x columns = MIX_BLOCK_ELEMENTS elements (4 MiB of float32), so
# each neighbour's row of the block is read from the cache, not from memory.
MIX_BLOCK_ELEMENTS = 1 << 20


def mix_method(A: Tensor, method: str = "auto") -> str:
    """The way `mix` sums with A (S, S): `method` itself unless "auto", which is "neighbours" when no row has
    more than S / `SPARSE_MIX_MIN_SILOS_PER_NEIGHBOUR` non-zeros and "matmul" otherwise."""
    if method not in MIX_METHODS:
        raise ValueError(f"mix method: {method!r} is not one of {list(MIX_METHODS)}")
    if method != "auto":
        return method
    n = A.shape[0]
    longest = int((torch.as_tensor(A) != 0).sum(dim=1).max()) if n else 0
    return "neighbours" if longest * SPARSE_MIX_MIN_SILOS_PER_NEIGHBOUR <= n else "matmul"


def neighbour_slots(A: Tensor) -> tuple[Tensor, Tensor]:
    """A (S, S) as slots: `index (S, k)` int64 and `weight (S, k)` float64 (CPU), row i's non-zeros A_ij in
    increasing j, padded to the longest row's k with (i, 0.0); an all-zero row gets one slot (i, 0.0)."""
    A = torch.as_tensor(A).detach().to("cpu", torch.float64)
    n = A.shape[0]
    nonzero = A != 0
    k = max(1, int(nonzero.sum(dim=1).max())) if n else 1
    # a stable sort puts each row's non-zero columns first, in increasing column order
    order = torch.sort((~nonzero).to(torch.int8), dim=1, stable=True).indices[:, :k]
    present = torch.gather(nonzero, 1, order)
    index = torch.where(present, order, torch.arange(n)[:, None].expand(n, k))
    weight = torch.where(present, torch.gather(A, 1, order), torch.zeros((), dtype=torch.float64))
    return index, weight


def mix_by_neighbours(rows: Tensor, index: Tensor, weight: Tensor) -> Tensor:
    """out_i = Σ_k weight[i, k] rows[index[i, k]], the slots summed in order (`neighbour_slots`).

    rows: `(S, P)`; index `(S, k)` int64 and weight `(S, k)` in rows' dtype, on rows' device. Returns
    `(S, P)`. On the CPU in blocks of columns (`MIX_BLOCK_ELEMENTS`), whole rows on a GPU."""
    n, columns = rows.shape
    out = torch.empty((n, columns), dtype=rows.dtype, device=rows.device)
    step = max(1, MIX_BLOCK_ELEMENTS // max(n, 1)) if rows.device.type == "cpu" else max(columns, 1)
    for start in range(0, columns, step):
        block, total = rows[:, start:start + step], out[:, start:start + step]
        torch.mul(block.index_select(0, index[:, 0]), weight[:, :1], out=total)
        for slot in range(1, index.shape[1]):
            total.addcmul_(block.index_select(0, index[:, slot]), weight[:, slot:slot + 1])
    return out


def held_alike(value: Tensor) -> bool:
    """Whether every silo holds the same tensor: `value (S, ...)` broadcast over the silos (stride 0) or with
    equal rows. A few leading elements are compared first, so an entry that differs (any trained weight) costs
    almost nothing to reject."""
    n = value.shape[0]
    if n < 2 or value.stride(0) == 0 or value[0].numel() == 0:
        return True
    if value.device.type == "meta":  # no values to compare (the device checks run the algorithms on it)
        return False
    rows = value.reshape(n, -1)
    probe = rows[:, :8]
    return bool((probe == probe[:1]).all()) and bool((rows == rows[:1]).all())


def mask_consensus(A: Tensor, present: Tensor) -> Tensor:
    """A (S, S) restricted to the silos `present` (S,) bool this round, float64 (S, S).

    An absent silo neither sends nor mixes: its row is e_i (it keeps its model) and no present row
    weighs it. A present silo's row is renormalised over its present in-neighbours and itself
    (a row that lost no weight is A's row, bit for bit); a present silo with no present in-neighbour
    (or whose present weights do not sum to a positive number) keeps its own model, row e_i. With
    every silo present this is A itself. For a non-negative A the result is row-stochastic.
    """
    A = torch.as_tensor(A, dtype=torch.float64)
    present = torch.as_tensor(present, dtype=torch.bool)
    n = A.shape[0]
    if tuple(A.shape) != (n, n) or tuple(present.shape) != (n,):
        raise ValueError(f"mask_consensus needs A (S, S) and present (S,), got {tuple(A.shape)} and "
                         f"{tuple(present.shape)}")
    if bool(present.all()):
        return A
    keep = present[:, None] & present[None, :]  # (S, S): weight of j in i's row kept iff both are present
    masked = torch.where(keep, A, torch.zeros_like(A))
    lost = ((A != 0) & ~keep).any(dim=1)  # (S,) rows that lost a weight
    total = masked.sum(dim=1, keepdim=True)  # (S, 1)
    others = ((masked != 0) & ~torch.eye(n, dtype=torch.bool)).any(dim=1)  # a present in-neighbour is left
    renormalised = torch.where(lost[:, None], masked / torch.where(total > 0, total, torch.ones_like(total)), A)
    alone = ~present | ~others | (total.squeeze(1) <= 0)
    return torch.where(alone[:, None], torch.eye(n, dtype=torch.float64), renormalised)


def mix_one(buffers: dict[int, Tensor], weights: Tensor) -> Tensor:
    """One silo's gossip step alone, from the flat buffers it holds: Σ_j weights[j] x_j.

    buffers: silo j -> its flat buffer `(P,)` (`flatten`'s row j), for every j with weights[j] ≠ 0
             (the silo itself and its in-neighbours); weights: the silo's row of A, `(S,)`.
    The weights are cast to the buffers' dtype, as `mix` does, so the result is `mix`'s row i up to
    the summation order of the matmul (and to the rounding of an entry every silo holds alike, which `mix`
    leaves as it is and a silo, seeing only its neighbours, mixes). Returns `(P,)`.
    """
    needed = torch.nonzero(torch.as_tensor(weights) != 0).squeeze(1).tolist()
    missing = sorted(set(needed) - set(buffers))
    if missing:
        raise ValueError(f"mix_one needs the buffers of silos {missing} (non-zero weights), got {sorted(buffers)}")
    if not needed:
        raise ValueError("mix_one: the consensus row is all-zero; a silo's row of A must sum to 1")
    rows = torch.stack([buffers[j] for j in needed])  # (k, P)
    return torch.as_tensor(weights)[needed].to(dtype=rows.dtype, device=rows.device) @ rows


def dpasgd_should_mix(step: int, local_steps: int) -> bool:
    """Whether DPASGD's iteration `step` is a mixing step (`eq:skipbatch_DFL`).

    Indexing: iteration k maps θ(k) to θ(k+1); a run counts iterations k = 1, 2, 3, ... (θ(1) is
    the initial model). Iteration k mixes iff k ≡ 0 (mod u + 1), and k = 0 never mixes. So with
    u = `local_steps`: iterations 1..u are local SGD steps, u+1 mixes, u+2..2u+1 are local, 2u+2
    mixes, ...: exactly u local steps, then one mixing step.
    """
    if local_steps < 1:
        raise ValueError(f"local_steps (u) must be >= 1, got {local_steps}")
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    return step > 0 and step % (local_steps + 1) == 0


def consensus_distance(stacked: StackedState) -> float:
    """(1/S) Σ_i ||θ_i − θ̄||², θ̄ = (1/S) Σ_i θ_i the unweighted mean over silos.

    The norm is the Euclidean norm over all floating-point entries together (the flat buffer);
    integer entries are ignored. Computed in float64. 0 iff all silos hold the same model.
    """
    flat, _ = flatten(stacked)
    flat = flat.detach().double()
    return float(((flat - flat.mean(dim=0, keepdim=True)) ** 2).sum(dim=1).mean())
