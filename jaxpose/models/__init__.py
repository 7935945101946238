"""HRNet landmark model and the single-object detector built on it."""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax.numpy as jnp

from jaxpose.models.detector import N_OUTPUTS as DETECTOR_OUTPUTS
from jaxpose.models.detector import decode_box_candidates, decode_boxes, detector_loss, detector_maps
from jaxpose.models.hrnet import HRNet, hrnet_small, init_variables

if TYPE_CHECKING:
    from jaxpose.train.config import ModelConfig


def build_hrnet(cfg: "ModelConfig", n_out: int) -> HRNet:
    return HRNet(
        n_out=n_out,
        width=cfg.width,
        stem_channels=cfg.stem_channels,
        stage1_planes=cfg.stage1_planes,
        stage1_blocks=cfg.stage1_blocks,
        stage_modules=cfg.stage_modules,
        stage_blocks=cfg.stage_blocks,
        lowest_branch_blocks=cfg.lowest_branch_blocks,
        head=cfg.head,
        head_channels=cfg.head_channels,
        upsample=cfg.upsample,
        dtype=jnp.dtype(cfg.dtype),
        conv_path=cfg.conv_path,
        up2_path=cfg.up2_path,
        block_outputs=cfg.block_outputs,
    )


__all__ = ["DETECTOR_OUTPUTS", "HRNet", "build_hrnet", "decode_box_candidates", "decode_boxes", "detector_loss", "detector_maps", "hrnet_small", "init_variables"]
