"""One model = the shared encoder + one decoder plugin, with PGP's two-stage training switch."""

from __future__ import annotations

from typing import Any, Literal

import torch
from torch import Tensor, nn

from predzoo.data.batch import Batch
from predzoo.errors import PluginError
from predzoo.model.base import Decoder
from predzoo.model.encoder import Encoder
from predzoo.model.types import EncoderOutput, Prediction, Targets
from predzoo.options import config_dict

Stage = Literal["pretrain", "finetune"]
STAGES: tuple[str, ...] = ("pretrain", "finetune")


class Predictor(nn.Module):
    """Encoder + decoder: what a training loop, an evaluator and an exporter hold.

    Usage::

        model = build_predictor("gat2", "pgp")              # predzoo.registry: registry.toml presets
        model.set_stage("pretrain")                          # decode along ground-truth traversals
        pred = model(batch, generator=g)                     # Prediction: traj (B,K,12,2), probs (B,K)
        losses = model.loss(batch, pred)                     # {"reg": …, "bc": …, "total": …}
        losses["total"].backward()
        model.set_stage("finetune")                          # decode along sampled traversals
        pred = model.predict(batch)                          # eval mode, no grad, never teacher-forced

    Stages (paper appendix A.6): in ``"pretrain"`` a training-mode forward hands the targets to the
    decoder, which decodes along the ground-truth traversal (PGP, Traversal-only) or goal (Goals+LV);
    in ``"finetune"`` (the default) and in eval mode it decodes along its own samples. Decoders without a
    teacher-forced mode (``decoder.teacher_forced`` is False: LV-only, MTP) behave the same in both
    stages. All sampling (traversals, z, K-means seeding) draws from ``generator`` when one is given, so
    a seeded generator makes a forward pass reproducible.
    """

    def __init__(self, encoder: Encoder, decoder: Decoder, stage: Stage = "finetune") -> None:
        super().__init__()
        self.encoder = encoder
        self.decoder = decoder
        self.stage: Stage = "finetune"
        self.set_stage(stage)

    def set_stage(self, stage: Stage) -> Predictor:
        """Switch between pre-training on ground-truth traversals and fine-tuning on sampled ones."""
        if stage not in STAGES:
            raise PluginError(f"unknown training stage '{stage}' (known: {', '.join(STAGES)})")
        self.stage = stage
        return self

    def encode(self, batch: Batch) -> EncoderOutput:
        return self.encoder(batch)

    def forward(
        self, batch: Batch, *, generator: torch.Generator | None = None, teacher_forcing: bool | None = None
    ) -> Prediction:
        """Predict for ``batch``.

        :param teacher_forcing: force (True) or forbid (False) decoding along the ground truth; by default
            it is on exactly in the ``"pretrain"`` stage in training mode.
        """
        if teacher_forcing is None:
            teacher_forcing = self.stage == "pretrain" and self.training
        targets = Targets.from_batch(batch) if teacher_forcing else None
        return self.decoder(self.encode(batch), targets, generator=generator)

    def loss(self, batch: Batch, pred: Prediction) -> dict[str, Tensor]:
        """The decoder's named loss terms for ``pred`` on ``batch``; back-propagate ``["total"]``."""
        return self.decoder.loss(pred, Targets.from_batch(batch))

    @torch.no_grad()
    def predict(self, batch: Batch, *, generator: torch.Generator | None = None) -> Prediction:
        """Inference: eval mode, no gradient, sampled traversals; restores the previous mode."""
        was_training = self.training
        self.eval()
        try:
            return self(batch, generator=generator, teacher_forcing=False)
        finally:
            self.train(was_training)

    def num_parameters(self, trainable_only: bool = True) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    def describe(self) -> dict[str, Any]:
        """Provenance for checkpoints and reports: the configs and the decoder plugin's name."""
        return {
            "encoder": config_dict(self.encoder.config),
            "decoder": self.decoder.name,
            "decoder_config": config_dict(self.decoder.config),
            "teacher_forced": self.decoder.teacher_forced,
            "stage": self.stage,
            "parameters": self.num_parameters(),
        }
