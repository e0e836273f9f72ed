"""Element-wise optimisers over stacked `(S, ...)` tensors: exactly one torch.optim optimiser (defaults: no
nesterov/amsgrad/centered) per silo. The buffers live on the parameters' device, Adam's per-silo step counters
on the CPU, as torch.optim keeps them."""

from __future__ import annotations

import torch
from torch import Tensor


def _on(rows: Tensor, like: Tensor) -> Tensor:
    """`rows` (k,) int64 on `like`'s device, to index its leading dimension."""
    return rows.to(like.device)


# On the CPU the optimisers update each stacked tensor a block of silos at a time, about 1 MiB of fp32 per
# block: every element-wise pass then reads what the previous one wrote from the cache, not from memory. One
# pass per operation over a whole (79, 1024, 256) tensor streams 83 MB through memory five or six times
# (`benchmarks/federated_rounds.py --compare-before`, with `--optimizer-blocks none`, measures the difference).
# On a GPU a block is the whole tensor (more, smaller kernels would only add launches).
CPU_BLOCK_ELEMENTS = 1 << 18


def silo_blocks(tensor: Tensor, block_elements: int | None) -> list[slice]:
    """Slices of `tensor`'s leading (silo) dimension, each at most `block_elements` elements (but at least one
    silo), covering it in order; one slice of every silo for block_elements None."""
    n = tensor.shape[0]
    per_silo = max(1, tensor[0].numel()) if n else 1
    rows = n if block_elements is None else max(1, block_elements // per_silo)
    return [slice(start, min(start + rows, n)) for start in range(0, n, rows)] or [slice(0, 0)]


class StackedOptimizer:
    """Common state handling: `self.state[buffer][param_name] -> (S, *shape)` plus a step counter.

    lr: a float, or a `(S,)` tensor for one learning rate per silo. Mutable between steps (an
    adaptive learning rate just assigns `opt.lr`); it is configuration, not state, so it is not
    in `state_dict()`. block_elements: on the CPU, how many elements of a stacked tensor one block of
    the update covers (`CPU_BLOCK_ELEMENTS`; None: each tensor in one block, as on a GPU). The blocks
    change the order of memory traffic, not the arithmetic: every element gets the same operations.
    """

    buffers: tuple[str, ...] = ()
    # the class's update of one whole stacked tensor as a pure function that a compiler may fuse (`use_kernel`);
    # None where the class has none (SGD, Adam: their updates stay eager)
    kernel_fn = None

    def __init__(self, lr: float | Tensor, weight_decay: float, block_elements: int | None = CPU_BLOCK_ELEMENTS
                 ) -> None:
        if isinstance(lr, Tensor):
            if lr.dim() != 1 or (lr < 0).any():
                raise ValueError(f"per-silo lr must be a non-negative (S,) tensor, got shape {tuple(lr.shape)}")
        elif lr < 0:
            raise ValueError(f"lr must be >= 0, got {lr}")
        if weight_decay < 0:
            raise ValueError(f"weight_decay must be >= 0, got {weight_decay}")
        if block_elements is not None and block_elements < 1:
            raise ValueError(f"block_elements must be >= 1 (or None), got {block_elements}")
        self.lr = lr
        self.weight_decay = weight_decay
        self.block_elements = block_elements
        self._kernel = None
        self.n_steps = 0
        self.state: dict[str, dict[str, Tensor]] = {b: {} for b in self.buffers}

    def use_kernel(self, kernel) -> None:
        """Update each parameter by `kernel`, this class's `kernel_fn` compiled (runtime.compile = on, the batched
        engine), over its whole stacked tensor: the compiled kernel makes one pass over memory where the eager
        update makes one per operation, so the cache-sized blocks go (block_elements None). The arithmetic is
        the eager update's up to the compiler's rounding."""
        if self.kernel_fn is None:
            raise ValueError(f"{type(self).__name__} has no whole-tensor update to compile")
        self._kernel = kernel
        self.block_elements = None

    def _lr_for(self, param: Tensor, rows: slice) -> float | Tensor:
        """lr of the silos `rows`, broadcastable against their block `param (k, *shape)`: a float or
        `(k, 1, ..., 1)`."""
        if not isinstance(self.lr, Tensor):
            return self.lr
        return self.lr[rows].to(param).reshape(-1, *([1] * (param.dim() - 1)))

    def _decayed(self, param: Tensor, grad: Tensor) -> Tensor:
        # L2 weight decay folded into the gradient, as torch.optim's SGD/Adam/RMSprop do.
        return grad.add(param, alpha=self.weight_decay) if self.weight_decay else grad

    def _descend(self, param: Tensor, rows: slice, direction: Tensor, denominator: Tensor | None = None,
                 scale: float | Tensor | None = None) -> None:
        """θ ← θ − scale · direction [/ denominator] on the block `param` of silos `rows`; scale defaults to
        lr. A float scale goes through `add_` / `addcdiv_`, as torch.optim does; a per-silo one broadcasts."""
        scale = self._lr_for(param, rows) if scale is None else scale
        if isinstance(scale, Tensor):
            param.sub_(scale * (direction if denominator is None else direction / denominator))
        elif denominator is None:
            param.add_(direction, alpha=-scale)
        else:
            param.addcdiv_(direction, denominator, value=-scale)

    def step(self, params: dict[str, Tensor], grads: dict[str, Tensor | None], active: Tensor | None = None) -> None:
        """Update `params` (`(S, *shape)` each) in place from `grads`; a missing/None grad is skipped.

        active: `(S,)` bool, the silos that take this step (None: all). The others' parameters and
        optimiser state are left exactly as they were, as if their own optimiser had not been called.
        """
        self.n_steps += 1
        if isinstance(self.lr, Tensor):
            n = next(iter(params.values())).shape[0]
            if self.lr.shape[0] != n:
                raise ValueError(f"per-silo lr has {self.lr.shape[0]} entries, parameters have {n} silos")
        active = None if active is None else torch.as_tensor(active, dtype=torch.bool).cpu()
        idle = None if active is None or bool(active.all()) else ~active
        if idle is not None:
            for store in self.state.values():  # a counter saved shared by all silos (older states): one per silo
                for name, value in store.items():
                    if value.dim() == 0 and name in params:
                        store[name] = value.repeat(params[name].shape[0])
            rows = torch.nonzero(idle).squeeze(1)  # (k,) the idle silos, indexed on each tensor's own device
            kept_params = {name: param.index_select(0, _on(rows, param)) for name, param in params.items()}
            kept_state = {kind: {name: value.index_select(0, _on(rows, value)) for name, value in store.items()}
                          for kind, store in self.state.items()}
        with torch.no_grad():
            for name, param in params.items():
                grad = grads.get(name)
                if grad is None:
                    continue
                self._begin(name, param)
                grad = grad.detach()
                for block in silo_blocks(param, self.block_elements if param.device.type == "cpu" else None):
                    self._update(name, param[block], self._decayed(param[block], grad[block]), block)
            if idle is not None:  # the idle silos' rows back; a buffer created by this step starts at 0 for them
                for name, param in params.items():
                    param.index_copy_(0, _on(rows, param), kept_params[name])
                for kind, store in self.state.items():
                    for name, value in store.items():
                        if name in kept_state[kind]:
                            value.index_copy_(0, _on(rows, value), kept_state[kind][name])
                        else:
                            value.index_fill_(0, _on(rows, value), 0)

    def _begin(self, name: str, param: Tensor) -> None:
        """Before the blocks of `param`'s update: create its zero buffers (`_zero_buffers`) where missing."""
        for kind in self._zero_buffers():
            store = self.state[kind]
            if name not in store:
                store[name] = torch.zeros_like(param, memory_format=torch.contiguous_format)

    def _zero_buffers(self) -> tuple[str, ...]:
        """The buffers this configuration keeps per parameter, starting at zero."""
        return ()

    def _update(self, name: str, param: Tensor, grad: Tensor, rows: slice) -> None:
        """One step on the block `param` (k, *shape) of the silos `rows`, gradient `grad` (weight decay
        folded in); its buffers are `self.state[kind][name][rows]`."""
        raise NotImplementedError

    def state_dict(self) -> dict[str, Tensor]:
        """Tensors only (safetensors-ready): `"step"` and `"<buffer>/<param name>"` -> `(S, *shape)`."""
        out = {"step": torch.tensor(self.n_steps, dtype=torch.int64)}
        for kind, store in self.state.items():
            out.update({f"{kind}/{name}": value.clone() for name, value in store.items()})
        return out

    def to(self, device: torch.device) -> None:
        """Move the buffers to `device` (the parameters'); step counters stay on the CPU, as torch.optim's."""
        for kind, store in self.state.items():
            if kind != "step":
                for name, value in store.items():
                    store[name] = value.to(device)

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        """Restore what `state_dict()` returned (on the CPU, as saved: `to` moves it); unknown keys raise
        ValueError naming them."""
        if "step" not in state:
            raise ValueError("optimiser state has no 'step' entry")
        restored: dict[str, dict[str, Tensor]] = {b: {} for b in self.buffers}
        for key, value in state.items():
            if key == "step":
                continue
            kind, _, name = key.partition("/")
            if kind not in restored or not name:
                raise ValueError(f"unknown optimiser state key {key!r}; expected 'step' or "
                                 f"'<buffer>/<param>' with buffer in {list(self.buffers)}")
            restored[kind][name] = value.clone()
        self.n_steps = int(state["step"])
        self.state = restored


class StackedSGD(StackedOptimizer):
    """torch.optim.SGD (dampening 0, no nesterov) per silo: b ← m b + g (b₁ = g); θ ← θ − lr b."""

    buffers = ("momentum_buffer",)

    def __init__(self, lr: float | Tensor, momentum: float = 0.0, weight_decay: float = 0.0,
                 block_elements: int | None = CPU_BLOCK_ELEMENTS) -> None:
        super().__init__(lr, weight_decay, block_elements)
        self.momentum = momentum

    def _zero_buffers(self) -> tuple[str, ...]:
        return ("momentum_buffer",) if self.momentum else ()

    def _update(self, name: str, param: Tensor, grad: Tensor, rows: slice) -> None:
        if self.momentum:  # b starts at 0, so the first step's m·0 + g is exactly g, as torch.optim's b₁ = g
            grad = self.state["momentum_buffer"][name][rows].mul_(self.momentum).add_(grad)
        self._descend(param, rows, grad)


class StackedAdam(StackedOptimizer):
    """torch.optim.Adam (L2 weight decay, no amsgrad) per silo.

    m ← β₁ m + (1−β₁) g;  v ← β₂ v + (1−β₂) g²;  θ ← θ − lr/(1−β₁ᵗ) · m / (√v/√(1−β₂ᵗ) + ε)
    """

    buffers = ("exp_avg", "exp_avg_sq", "step")  # step (S,): per parameter and silo, as torch.optim.Adam counts

    def __init__(self, lr: float | Tensor = 1e-3, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8, weight_decay: float = 0.0, block_elements: int | None = CPU_BLOCK_ELEMENTS
                 ) -> None:
        super().__init__(lr, weight_decay, block_elements)
        self.betas = betas
        self.eps = eps
        self._one_clock = True  # whether every silo has taken as many steps (set per parameter by `_begin`)

    def _zero_buffers(self) -> tuple[str, ...]:
        return ("exp_avg", "exp_avg_sq")

    def _begin(self, name: str, param: Tensor) -> None:
        super()._begin(name, param)
        steps = self._silo_steps(name, param.shape[0]).add_(1)  # (S,), once per step of every silo
        # decided over all silos, not per block, so that blocks never change which arithmetic a silo gets
        self._one_clock = bool((steps == steps[0]).all())

    def _update(self, name: str, param: Tensor, grad: Tensor, rows: slice) -> None:
        beta1, beta2 = self.betas
        exp_avg = self.state["exp_avg"][name][rows]
        exp_avg_sq = self.state["exp_avg_sq"][name][rows]
        exp_avg.lerp_(grad, 1 - beta1)
        exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        steps = self.state["step"][name][rows]  # (k,)
        lr = self._lr_for(param, rows)
        if self._one_clock:  # every silo on the same clock: plain floats, as torch.optim
            t = int(steps[0])
            step_size = lr / (1 - beta1 ** t)
            denom = (exp_avg_sq.sqrt() / (1 - beta2 ** t) ** 0.5).add_(self.eps)
        else:  # silos that skipped steps (absent from rounds) correct with their own t
            shape = (-1, *[1] * (param.dim() - 1))
            bias1 = torch.tensor([1 - beta1 ** int(t) for t in steps], dtype=torch.float64).reshape(shape)
            bias2 = torch.tensor([(1 - beta2 ** int(t)) ** 0.5 for t in steps], dtype=torch.float64).reshape(shape)
            step_size = (lr / bias1.to(param.device)).to(param.dtype)
            denom = (exp_avg_sq.sqrt() / bias2.to(dtype=param.dtype, device=param.device)).add_(self.eps)
        self._descend(param, rows, exp_avg, denom, scale=step_size)

    def _silo_steps(self, name: str, n_silos: int) -> Tensor:
        """The (S,) step counter of parameter `name` (a state saved with one shared counter is spread to S)."""
        store = self.state["step"]
        if name not in store:
            store[name] = torch.zeros(n_silos, dtype=torch.int64)
        elif store[name].dim() == 0:
            store[name] = store[name].repeat(n_silos)
        return store[name]


def rmsprop_update(param: Tensor, grad: Tensor, square_avg: Tensor, momentum_buffer: Tensor | None, lr: Tensor,
                   alpha: float, eps: float, momentum: float) -> None:
    """One RMSprop step (torch.optim.RMSprop's, not centered) in place on stacked tensors `(S, *shape)`, written
    as one function for a compiler to fuse into a single loop (`StackedRMSprop.kernel_fn`): v ← α v + (1−α) g²;
    d = g / (√v + ε); with a momentum buffer b ← m b + d and θ ← θ − lr b, else θ ← θ − lr d. lr is a tensor
    (0-d, or `(S, 1, ..., 1)` per silo), so that a new learning rate is an input, not a recompilation."""
    square_avg.mul_(alpha).addcmul_(grad, grad, value=1 - alpha)
    avg = square_avg.sqrt().add_(eps)
    if momentum_buffer is None:
        param.sub_(lr * (grad / avg))
    else:
        param.sub_(lr * momentum_buffer.mul_(momentum).addcdiv_(grad, avg))


class StackedRMSprop(StackedOptimizer):
    """torch.optim.RMSprop (not centered) per silo: the paper's optimiser.

    v ← α v + (1−α) g²;  d = g / (√v + ε);  with momentum b ← m b + d, θ ← θ − lr b; else θ ← θ − lr d
    """

    buffers = ("square_avg", "momentum_buffer")
    kernel_fn = staticmethod(rmsprop_update)

    def __init__(self, lr: float | Tensor = 1e-2, alpha: float = 0.99, eps: float = 1e-8,
                 momentum: float = 0.0, weight_decay: float = 0.0, block_elements: int | None = CPU_BLOCK_ELEMENTS
                 ) -> None:
        super().__init__(lr, weight_decay, block_elements)
        self.alpha = alpha
        self.eps = eps
        self.momentum = momentum

    def _zero_buffers(self) -> tuple[str, ...]:
        return ("square_avg", "momentum_buffer") if self.momentum else ("square_avg",)

    def _update(self, name: str, param: Tensor, grad: Tensor, rows: slice) -> None:
        square_avg = self.state["square_avg"][name][rows]
        if self._kernel is not None:  # runtime.compile: the fused whole-tensor update
            lr = self._lr_for(param, rows)
            lr = lr if isinstance(lr, Tensor) else torch.tensor(lr, dtype=param.dtype, device=param.device)
            buffer = self.state["momentum_buffer"][name][rows] if self.momentum else None
            self._kernel(param, grad, square_avg, buffer, lr, self.alpha, self.eps, self.momentum)
            return
        square_avg.mul_(self.alpha).addcmul_(grad, grad, value=1 - self.alpha)
        avg = square_avg.sqrt().add_(self.eps)
        if self.momentum:
            direction = self.state["momentum_buffer"][name][rows].mul_(self.momentum).addcdiv_(grad, avg)
            self._descend(param, rows, direction)
        else:
            self._descend(param, rows, grad, avg)


OPTIMIZERS: dict[str, type[StackedOptimizer]] = {
    "sgd": StackedSGD,
    "adam": StackedAdam,
    "rmsprop": StackedRMSprop,
}
