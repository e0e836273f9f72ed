"""The engines that run every silo's local steps in one process (the simulator's; one-silo
`LoopEngine`s are also what a torch.distributed rank or a Flower ClientApp runs).

`LoopEngine` is the readable reference: one module and one torch.optim optimiser per silo.
`BatchedEngine` stacks all silos' parameters `(silos, ...)`, runs one vmap-ped forward/backward
and element-wise optimisers over the stacked tensors; a test shows both end with the same
parameters. Both satisfy `Engine`.

Both run on the device of the template's parameters (`ltfed.devices.model_device`: the caller moves the
template to `runtime.device`): the silos' modules or stacked parameters and their optimiser state live
there, and each step's batches (built on the CPU by the silos' `BatchStream`s) are copied there from
pinned memory without blocking (`ltfed.devices.to_device`). Losses come back to the CPU once per call.
"""

from __future__ import annotations

import copy
from typing import Protocol

import numpy as np
import torch
from torch import Tensor, nn
from torch.func import functional_call, grad_and_value, vmap

from ltfed.data.windows import RunBatch
from ltfed.devices import RuntimeConfig, autocast, compiled, model_device, resolve_precision, to_device
from ltfed.errors import ConfigError
from ltfed.federated.algorithms import (StackedAdam, StackedRMSprop, StackedSGD, StackedState, fedprox_penalty,
                                        stack_states, unstack_state)
from ltfed.federated.config import FederationConfig
from ltfed.federated.rounds import Proximal
from ltfed.federated.silo import BatchStream
from ltfed.models.steering import SteeringModel
from ltfed.train.loop import TrainConfig, gradient_step, make_optimizer, masked_mse


class Engine(Protocol):
    """What the round protocol needs from an engine: local steps, and every silo's state stacked."""

    def local_steps(self, steps: int, lr: float, prox: Proximal | None, active: Tensor | None = None) -> list[float]:
        """`steps` optimiser steps on every silo at learning rate `lr`; each silo's mean loss.
        active: (S,) bool, the silos that train (None: all); the others' parameters, optimiser state
        and batch stream stay exactly as they are, and their loss is NaN."""

    def stacked_state(self) -> StackedState:
        """Every silo's state dict stacked: name -> (silos, *shape)."""

    def load_stacked(self, stacked: StackedState) -> None:
        """Set every silo's state from a stacked one (after aggregation or mixing)."""

    def optimizer_state(self) -> dict[str, Tensor]:
        """Every silo's optimiser state as flat tensors (saved with the resumable state)."""

    def load_optimizer_state(self, flat: dict[str, Tensor]) -> None:
        """Inverse of `optimizer_state`."""


class LoopEngine:
    """Reference engine: one module and one torch.optim optimiser per silo, stepped in a Python loop."""

    def __init__(self, template: SteeringModel, streams: list[BatchStream], train: TrainConfig,
                 runtime: RuntimeConfig | None = None) -> None:
        runtime = runtime or RuntimeConfig()
        self.models = [copy.deepcopy(template) for _ in streams]
        self.optimizers = [make_optimizer(train, [p for p in m.parameters() if p.requires_grad]) for m in self.models]
        self.streams = streams
        self.grad_clip = train.grad_clip
        self.device = model_device(template)
        self.precision = resolve_precision(runtime.precision, self.device)  # bf16: autocast on the forward pass
        # runtime.compile: one compiled graph serves every silo (torch.compile takes a module's parameters as inputs)
        self.loss = compiled(masked_mse, runtime.compile, self.device, "the loop engine's step")

    def local_steps(self, steps: int, lr: float, prox: Proximal | None, active: Tensor | None = None) -> list[float]:
        """`steps` optimiser steps on every (active) silo; each silo's mean loss (NaN: did not train)."""
        return [self._silo_steps(i, steps, lr, prox) if active is None or bool(active[i]) else float("nan")
                for i in range(len(self.models))]

    def _silo_steps(self, silo: int, steps: int, lr: float, prox: Proximal | None) -> float:
        model, optimizer = self.models[silo], self.optimizers[silo]
        model.train()
        for group in optimizer.param_groups:
            group["lr"] = lr
        params = [p for p in model.parameters() if p.requires_grad]
        losses = []
        for _ in range(steps):
            with autocast(self.precision, self.device):
                loss = self.loss(model, next(self.streams[silo]).to(self.device))
            objective = loss
            if prox is not None:
                own = {k: v for k, v in model.named_parameters() if v.requires_grad}
                objective = loss + fedprox_penalty(own, {k: prox.anchor[k] for k in own}, prox.mu)
            gradient_step(optimizer, objective, params, self.grad_clip)
            losses.append(loss.detach())
        return float(np.mean(torch.stack(losses).cpu().tolist()))  # one device sync per silo and call

    def stacked_state(self) -> StackedState:
        return stack_states([m.state_dict() for m in self.models])

    def optimizer_state(self) -> dict[str, Tensor]:
        """Every silo's torch.optim state as flat tensors `silo<i>/<param>/<key>`."""
        flat = {}
        for i, optimizer in enumerate(self.optimizers):
            for index, entries in optimizer.state_dict()["state"].items():
                for key, value in entries.items():
                    flat[f"silo{i}/{index}/{key}"] = torch.as_tensor(value).clone()
        return flat

    def load_optimizer_state(self, flat: dict[str, Tensor]) -> None:
        for i, optimizer in enumerate(self.optimizers):
            state: dict[int, dict[str, Tensor]] = {}
            for name, value in flat.items():
                silo, index, key = name.split("/")
                if silo == f"silo{i}":
                    state.setdefault(int(index), {})[key] = value
            optimizer.load_state_dict({"state": state, "param_groups": optimizer.state_dict()["param_groups"]})

    def load_stacked(self, stacked: StackedState) -> None:
        for i, model in enumerate(self.models):
            model.load_state_dict(unstack_state(stacked, i))


class _LossOnTokens(nn.Module):
    """forward(tokens, steering, valid, target_mask, rollout, labels, own, weights, hidden) -> the model's masked
    MSE: what vmap differentiates per silo. The last five are None where no silo's batch has them."""

    def __init__(self, model: SteeringModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, tokens: Tensor | None, steering_rad: Tensor, valid: Tensor, target_mask: Tensor,
                rollout: Tensor | None, labels: Tensor | None = None, own: Tensor | None = None,
                weights: Tensor | None = None, hidden: Tensor | None = None) -> Tensor:
        return masked_mse(self.model, RunBatch(None, steering_rad, valid, self.model.history_len, tokens, target_mask,
                                               rollout, labels=labels, own=own, weights=weights, hidden=hidden))


# the per-frame extras a silo's batch may carry (`RunBatch`), and what a batch without one stands for: its label is
# its recorded steering, none of its history is the model's own, every target weighs 1, it reads its history
BATCH_EXTRAS = ("labels", "own", "weights", "hidden")


def _extra_or_default(batch: RunBatch, name: str) -> Tensor:
    value = getattr(batch, name)
    if value is not None:
        return value
    if name == "labels":
        return batch.steering_rad
    if name == "own":
        return torch.zeros_like(batch.valid)
    if name == "hidden":
        return torch.zeros(batch.valid.shape[0], dtype=torch.bool)
    return torch.ones_like(batch.steering_rad)


SILOS_PER_PASS = 128  # silos in one vmap pass


class BatchedEngine:
    """All silos at once: parameters stacked (S, ...), one `vmap`-ped forward/backward per step over
    every silo's batch, element-wise optimisers over the stacked tensors (exactly one optimiser per silo).

    It trains on cached backbone features (or on steering alone), so the backbone must be frozen:
    batch statistics of a trainable BatchNorm would depend on how padding is batched. Everything
    not trained (the frozen backbone, buffers) is therefore the same in every silo and is kept
    once, shared by all silos (`vmap` in_dims None), not copied S times.
    """

    def __init__(self, template: SteeringModel, streams: list[BatchStream], train: TrainConfig,
                 runtime: RuntimeConfig | None = None) -> None:
        runtime = runtime or RuntimeConfig()
        if template.encodes_while_training:
            raise ConfigError("federation.engine = batched trains on cached features: set model.backbone.frozen = "
                              "true, or use federation.engine = loop")
        self.module = _LossOnTokens(copy.deepcopy(template)).train()
        n = len(streams)
        state = self.module.state_dict()
        trainable = {f"model.{k}" for k, p in template.named_parameters() if p.requires_grad}
        self.params = {k: v.detach().unsqueeze(0).repeat(n, *[1] * v.dim()) for k, v in state.items() if k in trainable}
        self.shared = {k: v.detach().clone() for k, v in state.items() if k not in trainable}
        self.n_silos = n
        self.keys = list(state)
        self.streams = streams
        self.grad_clip = train.grad_clip
        self.device = model_device(template)
        self.precision = resolve_precision(runtime.precision, self.device)  # bf16: autocast on the forward pass
        self.optimizer = _stacked_optimizer(train)
        if self.optimizer.kernel_fn is not None:  # runtime.compile: RMSprop's element-wise passes fused, one per tensor
            kernel = compiled(self.optimizer.kernel_fn, runtime.compile, self.device, "the batched engine's optimiser")
            if kernel is not self.optimizer.kernel_fn:
                self.optimizer.use_kernel(kernel)
        self.rollout = train.history_rollout_fraction > 0  # else no rollout tensor: nothing to vmap over
        # runtime.compile: the vmapped forward and backward of every silo compiled as one
        self._compile = runtime.compile
        self._grads: dict[tuple[bool, ...], object] = {}  # per set of extras the batches carry: its vmapped step

    def _grad(self, *args: Tensor | dict | None):
        """The vmapped gradient and loss over silos, for the optional arguments (rollout and `BATCH_EXTRAS`)
        that are present: a None one is not mapped."""
        present = tuple(a is not None for a in args[6:])
        if present not in self._grads:
            dims = (0, None, 0, 0, 0, 0) + tuple(0 if p else None for p in present)
            per_silo = vmap(grad_and_value(self._loss), in_dims=dims, randomness="different")
            self._grads[present] = compiled(per_silo, self._compile, self.device, "the batched engine's step")
        return self._grads[present](*args)

    def _chunked_grad(self, tokens: Tensor, steering: Tensor, valid: Tensor, targets: Tensor,
                      *optional: Tensor | None) -> tuple[dict[str, Tensor], Tensor]:
        """Per-silo gradients and losses, `SILOS_PER_PASS` silos per vmap pass: the working set stays
        bounded, so the cost of a round grows linearly with the number of silos. optional: rollout and the
        `BATCH_EXTRAS`, each (S, ...) or None."""
        n = steering.shape[0]
        grads, losses = [], []
        for start in range(0, n, SILOS_PER_PASS):
            part = slice(start, start + SILOS_PER_PASS)
            g, loss = self._grad({k: v[part] for k, v in self.params.items()},
                                 self.shared, tokens[part], steering[part], valid[part], targets[part],
                                 *(None if t is None else t[part] for t in optional))
            grads.append(g)
            losses.append(loss)
        if len(grads) == 1:
            return grads[0], losses[0]
        return {k: torch.cat([g[k] for g in grads]) for k in grads[0]}, torch.cat(losses)

    def _loss(self, params, shared, tokens, steering, valid, targets, rollout, labels, own, weights, hidden):
        with autocast(self.precision, self.device):  # bf16: the matrix products of each silo's forward pass
            return functional_call(self.module, {**params, **shared},
                                   (tokens, steering, valid, targets, rollout, labels, own, weights, hidden))

    def local_steps(self, steps: int, lr: float, prox: Proximal | None, active: Tensor | None = None) -> list[float]:
        """`steps` steps of every (active) silo in one vmap pass each. An inactive silo's slot is
        computed on an active silo's batch (the stacked shapes stay fixed) and its step undone by the
        optimiser (`StackedOptimizer.step(active=)`); its own stream is not drawn from."""
        if active is not None and not bool(active.any()):
            return [float("nan")] * self.n_silos
        training = [active is None or bool(active[i]) for i in range(self.n_silos)]
        stand_in = training.index(True)
        self.optimizer.lr = lr
        losses = []
        for _ in range(steps):
            drawn = {i: next(stream) for i, stream in enumerate(self.streams) if training[i]}
            batches = [drawn.get(i, drawn[stand_in]) for i in range(self.n_silos)]

            def stacked(name: str) -> Tensor:  # (S, ...) on the engine's device, stacked on the CPU
                return to_device(torch.stack([getattr(b, name) for b in batches]), self.device)

            tokens = stacked("tokens") if batches[0].tokens is not None else None
            steering, valid = stacked("steering_rad"), stacked("valid")
            targets = stacked("target_valid")  # honours each silo's target mask
            rollout = stacked("rollout") if self.rollout else None
            extras = [to_device(torch.stack([_extra_or_default(b, name) for b in batches]), self.device)
                      if any(getattr(b, name) is not None for b in batches) else None for name in BATCH_EXTRAS]
            if tokens is None:  # a model that reads no frames: vmap needs a tensor, any will do
                tokens = torch.zeros(len(batches), 1, device=self.device)
            grads, loss = self._chunked_grad(tokens, steering, valid, targets, rollout, *extras)
            if prox is not None:
                for k in grads:
                    grads[k] = grads[k] + prox.mu * (self.params[k] - prox.anchor[k.removeprefix("model.")])
            if self.grad_clip > 0:
                _clip_per_silo(grads, self.grad_clip)
            self.optimizer.step(self.params, grads, active)
            losses.append(loss)
        mean = torch.stack(losses).mean(dim=0).tolist()
        return [v if training[i] else float("nan") for i, v in enumerate(mean)]

    def optimizer_state(self) -> dict[str, Tensor]:
        return self.optimizer.state_dict()

    def load_optimizer_state(self, flat: dict[str, Tensor]) -> None:
        self.optimizer.load_state_dict(flat)
        self.optimizer.to(self.device)

    def stacked_state(self) -> StackedState:
        """name -> (S, *shape); the shared entries as broadcast views (no copies)."""
        def stacked(k: str) -> Tensor:
            if k in self.params:
                return self.params[k]
            return self.shared[k].unsqueeze(0).expand(self.n_silos, *self.shared[k].shape)

        return {k.removeprefix("model."): stacked(k) for k in self.keys}

    def load_stacked(self, stacked: StackedState) -> None:
        """Load the trained entries; the shared ones are equal in every silo and stay as they are."""
        for k in self.params:
            self.params[k].copy_(stacked[k.removeprefix("model.")])


def _stacked_optimizer(train: TrainConfig):
    # the same hyper-parameters as make_optimizer's torch.optim optimisers
    if train.optimizer == "rmsprop":
        return StackedRMSprop(lr=train.lr, alpha=0.99, eps=1e-8, momentum=train.momentum,
                              weight_decay=train.weight_decay)
    if train.optimizer == "sgd":
        return StackedSGD(lr=train.lr, momentum=train.momentum, weight_decay=train.weight_decay)
    return StackedAdam(lr=train.lr, weight_decay=train.weight_decay)


def _clip_per_silo(grads: dict[str, Tensor], max_norm: float) -> None:
    """torch.nn.utils.clip_grad_norm_ applied to each silo's gradients separately, in place: as it does, the
    norm of the tensors' norms (in their own dtype; a float64 sum of squares cost 17 % of a batched step)."""
    first = next(iter(grads.values()))
    norms = torch.stack([torch.linalg.vector_norm(g.reshape(g.shape[0], -1), dim=1) for g in grads.values()], dim=1)
    coef = (max_norm / (torch.linalg.vector_norm(norms, dim=1) + 1e-6)).clamp(max=1.0).to(first.dtype)
    for g in grads.values():
        g.mul_(coef.view(-1, *[1] * (g.dim() - 1)))


ENGINES = {"loop": LoopEngine, "batched": BatchedEngine}


def resolve_engine(fed: FederationConfig, model: SteeringModel) -> str:
    """`auto`: batched where it applies (frozen backbone or no images), else the loop engine."""
    if fed.engine != "auto":
        return fed.engine
    return "loop" if model.encodes_while_training else "batched"
