"""Steering models: what every model (LTTD and baselines) shares, and the LTTD model itself.

A steering model is `encode` (a backbone: one pass per frame) followed by `head` (the
fusion over the current frame's tokens, previous frames' pooled vectors and previous
steering). `forward_runs` scores every target position of a batch of runs while encoding
each frame once, which is what makes end-to-end temporal training cost about one backbone
pass per sample instead of `history_len + 1`.
"""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor, nn

from ltfed.contract import history_windows
from ltfed.models.backbones import Backbone
from ltfed.models.layers import SteeringHighway
from ltfed.models.lttd import LTTDConfig, LTTDFusion, full_interaction_parameters


class SteeringModel(nn.Module):
    """Base class. Subclasses set the flags and implement `head` (and `encode` if they see images).

    Steering enters and leaves in radians; inside, `head` works on standardised steering
    ((s - steering_mean) / steering_std, statistics of the training set, saved with the model).
    """

    uses_images: bool = True  # needs the current frame
    uses_history_frames: bool = False  # needs the previous frames' features
    uses_history_steering: bool = False  # reads previous steering (so closed-loop evaluation differs)
    # no gradient training at all (constant, previous_steering, steering_ar)
    fitted_in_closed_form: bool = False
    # part of the model (steering_ar; LTTD's highway) is solved in closed form from the training
    # targets' steering history, before any gradient step: `fit(gram, moment)`
    has_closed_form_part: bool = False

    def __init__(self, *, history_len: int) -> None:
        super().__init__()
        self.history_len = history_len
        self.register_buffer("steering_mean", torch.zeros(()))
        self.register_buffer("steering_std", torch.ones(()))

    def set_steering_statistics(self, mean: float, std: float) -> None:
        self.steering_mean.fill_(float(mean))
        self.steering_std.fill_(max(float(std), 1e-6))

    def fit(self, gram: Tensor, moment: Tensor) -> None:
        """Solve the closed-form part (`has_closed_form_part`) by least squares on the design
        [standardised steering history (history_len), 1] against the standardised target:
        gram = XᵀX (history_len + 1, history_len + 1) and moment = Xᵀy (history_len + 1,), sums over
        the training targets (`ltfed.train.loop.history_design_moments`; a federation sums its silos')."""

    def own_from_measured(self) -> None:
        """Before training on its own predictions: read a history of its own angles as it reads a measured one
        (a model that cannot tell them apart has nothing to do)."""

    @property
    def has_measured_readout(self) -> bool:
        """Whether the model has a linear read-out that only a measured history reaches (LTTD with
        `history_provenance`: its output layer and the highway's weights on measured angles), which
        `readout_inputs` and `set_measured_readout` refit in closed form."""
        return False

    def readout_inputs(self, batch) -> tuple[Tensor, Tensor]:
        """For a model with `has_measured_readout`: what that read-out reads for every target of `batch`
        (a `ltfed.data.windows.RunBatch`, runs x targets flattened), (features (N, k), history (N, history_len)
        standardised, or (N, 0) without a highway)."""
        raise NotImplementedError(f"{type(self).__name__} has no measured-history read-out")

    def set_measured_readout(self, solution: Tensor) -> None:
        """Set the measured-history read-out from its least-squares `solution` over the design
        [features (k), history (history_len or 0), 1] (`readout_inputs`)."""
        raise NotImplementedError(f"{type(self).__name__} has no measured-history read-out")

    @property
    def image_backbone(self) -> Backbone | None:
        """The backbone that encodes frames (the submodule `backbone`), or None for a model without one."""
        return self._modules.get("backbone")

    def encode(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """images (N, 3, H, W) -> (tokens (N, n_tokens, d), pooled (N, d)): the model's `backbone`."""
        backbone = self.image_backbone
        if backbone is None:
            raise NotImplementedError(f"{type(self).__name__} does not read images")
        return backbone(images)

    def head(self, tokens: Tensor | None, history_pooled: Tensor | None, steering_history: Tensor,
             history_mask: Tensor, own_mask: Tensor | None = None) -> Tensor:
        """tokens (B, n_tokens, d) of the current frame, history_pooled (B, history_len, d) (or what
        `history_frames` made of a batch of runs),
        steering_history (B, history_len) standardised, history_mask (B, history_len) bool,
        own_mask (B, history_len) bool or None: the slots that hold the model's own earlier predictions
        rather than measured steering (None: all measured; only models that read provenance use it)
        -> standardised steering (B,)."""
        raise NotImplementedError

    def standardise(self, steering_rad: Tensor) -> Tensor:
        return (steering_rad - self.steering_mean) / self.steering_std

    def to_radians(self, standardised: Tensor) -> Tensor:
        return standardised * self.steering_std + self.steering_mean

    def forward_runs(self, images: Tensor | None, steering_rad: Tensor, valid: Tensor) -> Tensor:
        """Predict every target position of a batch of runs.

        images (runs, length, 3, H, W) float (None for models that read no images),
        steering_rad (runs, length), valid (runs, length) bool -> (runs, length - history_len)
        predictions in radians for positions history_len .. length - 1 (padding positions
        among the targets get meaningless values; callers mask them).
        """
        return self.forward_tokens(self.encode_runs(images, valid), steering_rad, valid)

    def forward_batch(self, batch) -> Tensor:
        """A `ltfed.data.windows.RunBatch` -> (runs, length - history_len) radians, from the cached
        tokens it carries, else from its images."""
        tokens = batch.tokens if batch.tokens is not None else self.encode_runs(batch.images, batch.valid)
        shift = None
        own = batch.own  # steering the recording marks as the model's own executed angles (DAgger's rollouts)
        if batch.rollout is not None and self.uses_history_steering:  # training's own-prediction rollouts
            shift = self.rollout_history_shift(tokens, batch.steering_rad, batch.valid) * batch.rollout[:, None]
            positions = torch.arange(batch.valid.shape[1], device=batch.valid.device)
            rolled = batch.rollout[:, None] & (positions >= self.history_len) & batch.valid
            own = rolled if own is None else own | rolled
        return self.forward_tokens(tokens, batch.steering_rad, batch.valid, history_shift=shift, own=own,
                                   hidden=batch.hidden)

    @torch.no_grad()
    def rollout_history_shift(self, tokens: Tensor | None, steering_rad: Tensor, valid: Tensor) -> Tensor:
        """(runs, length) standardised: how far the model's own predictions, fed back as steering history
        from each run's first target on (as when it drives by itself), stray from the recorded steering;
        0 on the run's `history_len` leading positions, which keep the recorded history. Training then
        teaches the model to predict the recorded steering from the histories it makes itself (DAgger-style)."""
        recorded = self.standardise(steering_rad)
        own = self.feed_back(tokens, recorded[:, :self.history_len], valid)
        return (torch.cat([recorded[:, :self.history_len], own], dim=1) - recorded) * valid

    def feed_back(self, tokens: Tensor | None, start: Tensor, valid: Tensor) -> Tensor:
        """Predict a run's targets one after another, each prediction becoming the steering history of the
        next ones (closed loop): tokens (runs, length, n_tokens, d) or None, start (runs, history_len) the
        standardised steering before the first target, valid (runs, length) -> (runs, length - history_len)
        standardised. One head call per target position."""
        hist, length = self.history_len, valid.shape[1]
        window, predictions = start, []
        own = torch.zeros(valid.shape[0], hist, dtype=torch.bool, device=valid.device)  # `start` is measured
        for t in range(hist, length):
            mask = valid[:, t - hist:t]
            current = tokens[:, t] if tokens is not None else None
            pooled = tokens[:, t - hist:t, 0] if tokens is not None and self.uses_history_frames else None
            prediction = self.head(current, pooled, window * mask, mask, own & mask)
            predictions.append(prediction)
            window = torch.cat([window[:, 1:], prediction[:, None]], dim=1)
            own = torch.cat([own[:, 1:], torch.ones_like(own[:, :1])], dim=1)
        return torch.stack(predictions, dim=1)

    def encode_runs(self, images: Tensor | None, valid: Tensor) -> Tensor | None:
        """images (runs, length, 3, H, W) -> tokens (runs, length, n_tokens, d), each needed frame
        encoded once; positions that are padding (or history a model does not read) stay zero."""
        if not self.uses_images:
            return None
        runs, length = valid.shape
        needed = valid.clone()
        if not self.uses_history_frames:
            needed[:, :self.history_len] = False
        enc_tokens, _ = self.encode(images.flatten(0, 1)[needed.flatten()])
        tokens = enc_tokens.new_zeros(runs * length, *enc_tokens.shape[1:])
        tokens[needed.flatten()] = enc_tokens
        return tokens.view(runs, length, *enc_tokens.shape[1:])

    def forward_tokens(self, tokens: Tensor | None, steering_rad: Tensor, valid: Tensor,
                       history_shift: Tensor | None = None, own: Tensor | None = None,
                       hidden: Tensor | None = None) -> Tensor:
        """`forward_runs` after the backbone: tokens (runs, length, n_tokens, d) (or None), steering_rad,
        valid (runs, length) -> (runs, length - history_len) radians. Trains a head on cached features.
        history_shift (runs, length): added to the standardised steering read as history (the rollouts);
        own (runs, length) bool: the positions whose steering, read as history, is the model's own;
        hidden (runs,) bool: runs that read no history at all (every slot masked, as at an episode's start)."""
        runs, length = valid.shape
        hist = self.history_len
        current = pooled = None
        if tokens is not None:
            current = tokens[:, hist:].flatten(0, 1)  # (runs * targets, n_tokens, d)
            if self.uses_history_frames:  # the global token is the pooled vector
                frames, seen = tokens[:, :, 0], valid
                if hidden is not None:  # a hidden run's frames read as padding, as before an episode's start
                    seen = valid & ~hidden[:, None]
                    frames = frames * seen[..., None].to(frames.dtype)
                pooled = self.history_frames(frames, seen)
        mask = history_windows(valid, hist).flatten(0, 1)  # (runs * targets, H)
        steering = self.standardise(steering_rad)
        if history_shift is not None:
            steering = steering + history_shift
        steering_history = history_windows(steering * valid, hist).flatten(0, 1)
        own_mask = None if own is None else history_windows(own, hist).flatten(0, 1)
        if hidden is not None:
            seen = (~hidden)[:, None].expand(runs, length - hist).reshape(-1, 1)  # (runs * targets, 1)
            mask, steering_history = mask & seen, steering_history * seen
            own_mask = None if own_mask is None else own_mask & seen
        out = self.head(current, pooled, steering_history, mask, own_mask)
        return self.to_radians(out).view(runs, length - hist)

    def history_frames(self, pooled: Tensor, valid: Tensor):
        """What `head` reads of the previous frames, for every target of a batch of runs: pooled (runs, length,
        d) each position's pooled vector, valid (runs, length) -> (runs * targets, history_len, d) windows."""
        return history_windows(pooled, self.history_len).flatten(0, 1)

    @property
    def encodes_while_training(self) -> bool:
        """True when training must run the backbone (images read through trainable backbone
        parameters); otherwise every frame's features can be computed once and cached."""
        backbone = self.image_backbone
        return self.uses_images and backbone is not None and any(p.requires_grad for p in backbone.parameters())

    def count_parameters(self, trainable_only: bool = True) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    def parameter_report(self) -> dict[str, float]:
        """Trainable parameters; a model with a decomposed fusion adds its breakdown (LTTD, full fusion)."""
        return {"trainable": self.count_parameters()}


class LTTDModel(SteeringModel):
    """The paper's model: a backbone, the LTTD fusion (`eq:final_hypo`) and a linear head, plus, with
    `fusion.highway`, a linear autoregression on the steering history added to the head's output."""

    uses_history_frames = True
    uses_history_steering = True

    def __init__(self, *, backbone: Backbone, fusion: LTTDConfig, history_len: int) -> None:
        super().__init__(history_len=history_len)
        self.backbone = backbone
        self.fusion = LTTDFusion(fusion, frame_dim=backbone.out_dim, token_dim=backbone.out_dim,
                                 history_len=history_len)
        self.uses_history_frames = "frames" in fusion.modalities
        self.uses_history_steering = "steering" in fusion.modalities
        self.output = nn.Sequential(nn.LayerNorm(fusion.joint_dim) if fusion.normalize_joint else nn.Identity(),
                                    nn.Dropout(fusion.dropout), nn.Linear(fusion.joint_dim, 1))
        # with provenance, a second output layer for histories of the model's own predictions, blended by the
        # share of own slots: learning to drive on its own rollouts then moves the shared fusion but not the
        # measured-history output, which otherwise left the history-dominated regime behind the AR's fit
        self.own_output = None
        if fusion.history_provenance:
            self.own_output = nn.Linear(fusion.joint_dim, 1)
        self.highway = None
        if fusion.uses_highway:
            self.highway = SteeringHighway(history_len, trainable=fusion.highway == "ar",
                                           own_weights=fusion.history_provenance)
            self.has_closed_form_part = True
            # the fusion's contribution starts at exactly zero: the untrained model is the autoregression
            for layer in (self.output[-1], self.own_output):
                if layer is not None:
                    nn.init.zeros_(layer.weight)
                    nn.init.zeros_(layer.bias)

    def fit(self, gram: Tensor, moment: Tensor) -> None:
        if self.highway is not None:
            self.highway.fit(gram, moment)

    @torch.no_grad()
    def own_from_measured(self) -> None:
        """For a model never trained on its own predictions (behaviour cloning): the own-history output layer and
        highway weights take the measured ones' values and the provenance bits' input weights go to zero, so the
        model drives on its own history as it was taught to on a measured one, as a model without provenance
        bits does. Left untrained they predict the training mean in closed loop: a constant driver."""
        if not self.fusion.config.history_provenance:
            return
        self.own_output.weight.copy_(self.output[-1].weight)
        self.own_output.bias.copy_(self.output[-1].bias)
        if self.highway is not None and self.highway.own_weights is not None:
            self.highway.own_weights.copy_(self.highway.weights)
        self.fusion.forget_provenance_input()

    @property
    def has_measured_readout(self) -> bool:
        return self.own_output is not None

    @torch.no_grad()
    def readout_inputs(self, batch) -> tuple[Tensor, Tensor]:
        """As `SteeringModel.readout_inputs`: the output layer's input features (N, joint_dim) and the highway's
        steering history (N, history_len), read where `head` computes them (forward hooks, the model in eval
        mode, the history read as measured)."""
        seen: dict[str, Tensor] = {}

        def keep(name: str):
            def hook(_module, args, _output) -> None:  # None: the module's output stays as it is
                seen[name] = args[0]
            return hook

        hooks = [self.output[-1].register_forward_hook(keep("features"))]
        if self.highway is not None:
            hooks.append(self.highway.register_forward_hook(keep("history")))
        try:
            self.eval()
            self.forward_batch(replace(batch, own=None, rollout=None))
        finally:
            for hook in hooks:
                hook.remove()
        features = seen["features"].float()
        return features, seen.get("history", features.new_zeros(features.shape[0], 0)).float()

    @torch.no_grad()
    def set_measured_readout(self, solution: Tensor) -> None:
        width = self.output[-1].in_features
        self.output[-1].weight.copy_(solution[None, :width].to(self.output[-1].weight.dtype))
        self.output[-1].bias.copy_(solution[-1:].to(self.output[-1].bias.dtype))
        if self.highway is not None:
            self.highway.weights.copy_(solution[width:-1].to(self.highway.weights.dtype))

    def history_frames(self, pooled: Tensor, valid: Tensor):
        """As `SteeringModel.history_frames`; with `fusion.lag_embedding = after_activation` the windows of each
        frame's projections instead (`LTTDFusion.frame_projections`), computed once per position of a run."""
        if not self.fusion.shares_frames:
            return super().history_frames(pooled, valid)
        projections = self.fusion.frame_projections(pooled * valid[..., None])  # no frame: zero, as a padded slot
        hist, targets = self.history_len, valid.shape[1] - self.history_len
        # windows as a stack of history_len shifted slices, not `history_windows`' unfold: under torch.func.vmap
        # (the batched engine) unfold's backward has no batching rule and falls back to a loop over the silos
        windows = [torch.stack([p[:, k:k + targets] for k in range(hist)], dim=2).flatten(0, 1)
                   for p in (projections.factor, projections.value)]
        return projections._replace(factor=windows[0], value=windows[1])  # the lag terms are the slots' own

    def head(self, tokens, history_pooled, steering_history, history_mask, own_mask=None):
        if history_pooled is None:  # "image+steering": the frames modality is unused
            history_pooled = tokens.new_zeros(tokens.shape[0], self.history_len, tokens.shape[-1])
        if self.fusion.config.image_tokens == "global":
            tokens = tokens[:, :1]
        if not self.fusion.config.history_provenance:
            own_mask = None
        z = self.fusion(history_pooled, steering_history, tokens, history_mask, own_mask)
        # z is bfloat16 under autocast: cast before the LayerNorm (autocast's own cast there has no backward
        # under torch.func.vmap with per-silo LayerNorm weights: the batched engine)
        features = self.output[:-1](z.float())
        out = self.output[-1](features).squeeze(-1)
        if self.own_output is not None and own_mask is not None:
            own_share = (own_mask & history_mask).sum(1) / history_mask.sum(1).clamp(min=1)  # (B,) in [0, 1]
            out = out + own_share.to(out.dtype) * (self.own_output(features).squeeze(-1) - out)
        if self.highway is None:
            return out
        # with provenance the fitted autoregression extrapolates measured angles only; the model's own
        # predictions (closed loop) have weights of their own (`SteeringHighway.own_weights`)
        return out + self.highway(steering_history, own_mask)

    @property
    def image_token_count(self) -> int:
        """n3: how many current-frame tokens the fusion reads (`fusion.image_tokens`)."""
        return 1 if self.fusion.config.image_tokens == "global" else self.backbone.n_tokens

    def parameter_report(self) -> dict[str, float]:
        """Trainable parameters versus the fully parameterised interaction (the paper's decomposition rate)."""
        full = full_interaction_parameters(
            frame_dim=self.backbone.out_dim, token_dim=self.backbone.out_dim, n_tokens=self.image_token_count,
            history_len=self.history_len, joint_dim=self.fusion.config.joint_dim, inputs=self.fusion.config.inputs,
        )
        heads = [self.output] + ([self.own_output] if self.own_output is not None else [])
        fusion = sum(p.numel() for m in (self.fusion, *heads) for p in m.parameters())
        return {
            "trainable": self.count_parameters(),
            "fusion": fusion,
            "full_interaction": full,
            "decomposition_rate": full / fusion,
        }
