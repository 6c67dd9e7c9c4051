"""World-model configuration, presets and builders.

``WorldModelConfig`` is a small tree of dataclasses; ``build_world_model`` / ``build_occ_pretrain_model``
turn it into explicit keyword arguments, so no model class ever sees the config. Ablation switches follow
paper Tab. 1: ``latent="rssm"`` (row 2) is a 1D latent alone and requires ``ssp.enabled = dmb = mln =
False``; the MSSM rows add ``ssp``, then ``dmb``, then ``mln``; ``task_prompt`` is the last column.

Presets (``preset(name)``): ``debug`` for tests (a training step well under a second), ``cpu`` for the
2-core demo, ``paper`` for the published setting (ResNet101-DCN, BEV 200 x 200, occupancy 200 x 200 x 16,
T = L = 4). The occupancy grid is whatever ``occ_size`` says; the data pipeline resamples Occ3D's
200 x 200 x 16 labels to it.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, TypeVar

import torch
from torch import nn

from driveworld.classes import NUM_OCC_CLASSES
from driveworld.models.backbone import ResNetBackbone, load_backbone_weights
from driveworld.models.bev_net import BEVResNet
from driveworld.models.bevformer import BEVFormerEncoder
from driveworld.models.decoders import AdaINBEVGenerator, OccupancyHead, PolicyHead
from driveworld.models.encoder import BEVEncoder
from driveworld.models.losses import LossConfig
from driveworld.models.memory import VelocityHead
from driveworld.models.mssm import MSSM
from driveworld.models.neck import FPNNeck
from driveworld.models.occ_pretrain import OccupancyPretrainModel
from driveworld.models.prompt import TaskPrompt
from driveworld.models.ssp import SSPConfig, StaticScenePropagation
from driveworld.models.view_transform import BEVGrid, LiftSplatShoot
from driveworld.models.world_model import DriveWorld

M = TypeVar("M", bound=nn.Module)


@dataclass
class EncoderConfig:
    """Backbone + neck + view transform.

    ``weights``: the backbone's initial weights, a torchvision ResNet file (.pth / .pt / .safetensors) or an
    mmdet / mmdet3d checkpoint such as BEVFormer's ``r101_dcn_fcos3d_pretrain.pth`` (``models.weights``).
    ``style`` / ``frozen_stages``: mmdet's ResNet options (``models.backbone.ResNetBackbone``); the paper preset
    uses BEVFormer's caffe style and ``frozen_stages=1``, which is why it needs ``weights`` to train.
    ``bevformer_*``: the BEVFormer encoder (``models.bevformer``), defaults BEVFormer base's: 6 layers of 8 heads,
    4 reference heights per pillar, 8 cross-attention points per head and level (over ``feature_levels`` FPN
    levels from ``stride`` on), 4 temporal points; its camera embeddings are the model's ``num_cameras``.
    """

    depth: int = 18
    base_width: int = 64
    dcn: bool = False  # DCNv2 in stages 3 and 4, as BEVFormer's ResNet101-DCN
    weights: str | None = None
    style: Literal["pytorch", "caffe"] = "pytorch"  # stride on the 3x3 / 1x1 conv, and the input normalisation
    frozen_stages: int = -1  # -1 none, 0 the stem, k the stem and stages 1..k
    channels: int = 64  # C of the neck output and of the BEV features
    stride: int = 16  # neck output stride (of the first level)
    feature_levels: int = 1  # neck outputs at stride, 2 stride, ...: LSS reads 1, BEVFormer 4 (strides 8-64)
    view_transform: Literal["lss", "bevformer"] = "lss"
    depth_bins: tuple[float, float, float] = (1.0, 45.0, 1.0)  # LSS (start, stop, step) metres
    bevformer_layers: int = 6
    bevformer_heads: int = 8
    bevformer_heights: int = 4  # reference points per pillar
    bevformer_points: int = 8  # spatial cross-attention points per head and level, spread over the heights
    bevformer_temporal_points: int = 4  # temporal self-attention points per head
    bevformer_chunk_cameras: int = 0  # camera maps sampled at a time (0: all; 1 under activation checkpointing)
    # Freeze the backbone's BatchNorms (BEVFormer / UniAD: requires_grad=False, norm_eval=True); see ResNetBackbone.
    norm_eval: bool = False
    # Images through the backbone at a time under activation checkpointing, each group recomputed in backward
    # (0: 1 when norm_eval is on, else all at once; with trainable BatchNorm a group would get its own statistics).
    backbone_chunk: int = 0
    bev_blocks: int = 2  # residual blocks per level of the BEV encoder after the view transform (0: none)
    bev_levels: int = 3  # its resolution levels (models.bev_net)

    @staticmethod
    def drop_retired(data: dict) -> dict:
        """``data`` (a stored encoder config) without the keys of the single spatial cross-attention layer that the
        BEVFormer-class encoder replaced (``sca_*``): they never shaped an LSS model, so an earlier LSS run stays
        usable (resume, evaluate, ``--init``); a run of that layer has weights this encoder cannot load."""
        retired = [k for k in data if str(k).startswith("sca_")]
        if retired and data.get("view_transform", "lss") != "lss":
            raise ValueError(f"{retired}: a run of an earlier driveworld whose BEVFormer view transform was one "
                             "spatial cross-attention layer; the BEVFormer-class encoder (bevformer_*) that replaced "
                             "it cannot load its weights: train a new run")
        return {k: v for k, v in data.items() if k not in retired}

    def __post_init__(self) -> None:
        if self.style not in ("pytorch", "caffe"):
            raise ValueError(f"encoder.style must be 'pytorch' or 'caffe', got {self.style!r}")
        if not -1 <= self.frozen_stages <= 4:
            raise ValueError(f"encoder.frozen_stages must be in -1..4 (mmdet's), got {self.frozen_stages}")
        if self.feature_levels < 1 or (self.view_transform == "lss" and self.feature_levels != 1):
            raise ValueError(f"encoder.feature_levels must be >= 1, and 1 for view_transform=lss, got "
                             f"{self.feature_levels}")


@dataclass
class MSSMConfig:
    embed_dim: int = 512  # x_t in R^512 (Sec. 3.1)
    hidden_dim: int = 512
    state_dim: int = 64
    min_std: float = 0.1
    memory_size: int = 8  # DMB FIFO length
    memory_heads: int = 4
    num_objects: int = 16  # K objects whose velocities the MLN reads


@dataclass
class DecoderConfig:
    channels: int = 64  # width of m's and the prompt's AdaIN generators
    upsamples: int = 3
    occ_channels: int = 16  # C' per height in l
    policy_hidden: int = 256
    flow: bool = True  # occupancy-flow output; trained only on samples with HAS_FLOW


@dataclass
class WorldModelConfig:
    """The model and the temporal window it needs: the dataset builds clips of ``observe_steps`` (T)
    frames with images and ``imagine_steps`` (L) future frames of labels, ``num_cameras`` images of
    ``image_size`` (H, W) each, occupancy labels of ``occ_size`` (X, Y, Z) over ``grid``'s extent."""

    observe_steps: int = 4
    imagine_steps: int = 4
    num_cameras: int = 6
    image_size: tuple[int, int] = (64, 176)
    grid: BEVGrid = field(default_factory=lambda: BEVGrid(nx=50, ny=50))
    occ_size: tuple[int, int, int] = (100, 100, 8)
    num_classes: int = NUM_OCC_CLASSES
    latent: Literal["mssm", "rssm"] = "mssm"
    ssp: SSPConfig = field(default_factory=SSPConfig)  # Static Scene Propagation: Tab. 1's SSP column
    dmb: bool = True
    mln: bool = True
    task_prompt: bool = True
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    mssm: MSSMConfig = field(default_factory=MSSMConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.latent not in ("mssm", "rssm"):
            raise ValueError(f"latent must be 'mssm' or 'rssm', got {self.latent!r}")
        if self.latent == "rssm" and (self.ssp.enabled or self.dmb or self.mln):
            raise ValueError("latent='rssm' is the 1D-latent baseline of Tab. 1 (row 2): also set "
                             "ssp.enabled=False, dmb=False, mln=False")
        if self.encoder.view_transform not in ("lss", "bevformer"):
            raise ValueError(f"encoder.view_transform must be 'lss' or 'bevformer', "
                             f"got {self.encoder.view_transform!r}")
        if self.encoder.stride not in (4, 8, 16, 32):
            raise ValueError(f"encoder.stride must be a ResNet stage stride (4, 8, 16, 32), got "
                             f"{self.encoder.stride}")
        if self.encoder.backbone_chunk < 0 or (self.encoder.backbone_chunk and not self.encoder.norm_eval):
            raise ValueError(f"encoder.backbone_chunk={self.encoder.backbone_chunk} must be >= 0 and needs "
                             "encoder.norm_eval=true: with trainable BatchNorm each group of images would be "
                             "normalised with its own statistics, not the batch's")
        if self.mln and self.mssm.num_objects > self.grid.nx * self.grid.ny:
            raise ValueError(f"mssm.num_objects={self.mssm.num_objects} exceeds the "
                             f"{self.grid.ny}x{self.grid.nx} BEV cells it is picked from")
        if self.observe_steps < 1 or self.imagine_steps < 0:
            raise ValueError("observe_steps must be >= 1 and imagine_steps >= 0")


def build_encoder(cfg: EncoderConfig, grid: BEVGrid, num_cameras: int = 6) -> BEVEncoder:
    """The encoder of ``cfg`` over ``grid``; ``num_cameras``: the rig's (the BEVFormer encoder's camera embeddings)."""
    stages = [s for s, stride in zip((1, 2, 3, 4), (4, 8, 16, 32), strict=True) if stride >= cfg.stride]
    backbone = ResNetBackbone(cfg.depth, cfg.base_width, dcn_stages=(3, 4) if cfg.dcn else (),
                              out_stages=stages, norm_eval=cfg.norm_eval, style=cfg.style,
                              frozen_stages=cfg.frozen_stages)
    if cfg.weights:
        load_backbone_weights(backbone, cfg.weights)
    neck = FPNNeck(backbone.out_channels, backbone.out_strides, cfg.channels, cfg.stride, cfg.feature_levels)
    if cfg.view_transform == "lss":
        view = LiftSplatShoot(cfg.channels, cfg.channels, grid, cfg.depth_bins)
    else:
        view = BEVFormerEncoder(cfg.channels, grid, num_cameras, cfg.bevformer_layers, cfg.bevformer_heads,
                                cfg.feature_levels, cfg.bevformer_heights, cfg.bevformer_points,
                                cfg.bevformer_temporal_points, chunk_cameras=cfg.bevformer_chunk_cameras)
    bev_net = BEVResNet(cfg.channels, cfg.bev_blocks, cfg.bev_levels) if cfg.bev_blocks else None
    return BEVEncoder(backbone, neck, view, cfg.stride, bev_net=bev_net, backbone_chunk=cfg.backbone_chunk)


def _build_prompt(cfg: WorldModelConfig) -> TaskPrompt | None:
    if not cfg.task_prompt:
        return None
    return TaskPrompt(cfg.encoder.channels, (cfg.grid.ny, cfg.grid.nx), cfg.decoder.channels,
                      cfg.decoder.upsamples)


def _build_occupancy_head(cfg: WorldModelConfig) -> OccupancyHead:
    return OccupancyHead(cfg.encoder.channels, cfg.occ_size, cfg.num_classes, cfg.decoder.occ_channels,
                         cfg.decoder.flow)


def _seeded(name: str, build: Callable[[], M]) -> M:
    """``build()`` with torch's generator seeded from the global seed and ``name``, restored afterwards."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed((torch.initial_seed() * 1_000_003 + zlib.crc32(name.encode())) % 2**63)
        return build()


def _shared_modules(cfg: WorldModelConfig) -> dict[str, nn.Module | None]:
    """The modules both pre-training objectives share: encoder, occupancy decoder l and prompt (or None).

    Each draws its initial weights from a stream named after it, so they start from the same weights whichever
    objective or ablation switch builds them, and whatever was built before them: a comparison of objectives or
    ablation rows does not also compare initialisations (so their step-0 outputs agree)."""
    return {"encoder": _seeded("encoder", lambda: build_encoder(cfg.encoder, cfg.grid, cfg.num_cameras)),
            "occupancy_head": _seeded("occupancy_head", lambda: _build_occupancy_head(cfg)),
            "prompt": _seeded("prompt", lambda: _build_prompt(cfg))}


def build_world_model(cfg: WorldModelConfig) -> DriveWorld:
    c, bev_hw = cfg.encoder.channels, (cfg.grid.ny, cfg.grid.nx)
    m = cfg.mssm
    mssm = MSSM(c, bev_hw, embed_dim=m.embed_dim, hidden_dim=m.hidden_dim, state_dim=m.state_dim,
                min_std=m.min_std, dmb=cfg.dmb, memory_size=m.memory_size, memory_heads=m.memory_heads,
                mln=cfg.mln, num_objects=m.num_objects)
    return DriveWorld(
        **_shared_modules(cfg),
        mssm=mssm,
        state_decoder=AdaINBEVGenerator(mssm.feature_dim, cfg.decoder.channels, c, bev_hw,
                                        cfg.decoder.upsamples),
        policy=PolicyHead(mssm.feature_dim, cfg.decoder.policy_hidden),
        grid=cfg.grid,
        loss=cfg.loss,
        ssp=StaticScenePropagation(c, frame=cfg.ssp.frame) if cfg.ssp.enabled else None,
        velocity_head=VelocityHead(c, m.num_objects) if cfg.mln else None,
        seed=cfg.seed,
    )


def build_occ_pretrain_model(cfg: WorldModelConfig) -> OccupancyPretrainModel:
    """The single-frame occupancy baseline on the same encoder, decoder and prompt settings."""
    return OccupancyPretrainModel(**_shared_modules(cfg), loss=cfg.loss)


def debug() -> WorldModelConfig:
    """Tests: 2 cameras of 32 x 88, ResNet-18 at 1/4 width, BEV and occupancy 25 x 25 (x 4), T = L = 2."""
    return WorldModelConfig(
        observe_steps=2, imagine_steps=2, num_cameras=2, image_size=(32, 88),
        grid=BEVGrid(nx=25, ny=25), occ_size=(25, 25, 4),
        encoder=EncoderConfig(depth=18, base_width=16, channels=32, stride=8, depth_bins=(1.0, 41.0, 2.5)),
        mssm=MSSMConfig(embed_dim=64, hidden_dim=64, state_dim=16, memory_size=4, memory_heads=2,
                        num_objects=4),
        decoder=DecoderConfig(channels=32, upsamples=2, occ_channels=8, policy_hidden=64),
    )


def cpu() -> WorldModelConfig:
    """README demo on 2 cores: 6 cameras of 64 x 176, ResNet-18, BEV 50 x 50, occupancy 100 x 100 x 8.

    The BEV encoder (``models.bev_net``) and ENet class weights are what let the encoder fit occupancy beyond
    the label prior on our world (docs/results.md)."""
    return WorldModelConfig(
        encoder=EncoderConfig(depth=18, channels=64, stride=16),
        mssm=MSSMConfig(embed_dim=512, hidden_dim=256, state_dim=64),
        loss=LossConfig(class_weighting="enet"),
    )


def paper() -> WorldModelConfig:
    """Paper Sec. 4.1: ResNet101-DCN, BEV 200 x 200, occupancy 200 x 200 x 16, T = L = 4. The view transform
    is BEVFormer base's encoder (6 layers of temporal self- and spatial cross-attention on 4 FPN levels at
    strides 8-64, ``models.bevformer``) and the backbone is BEVFormer's and UniAD's, in which the pre-trained
    encoder is fine-tuned: caffe style, frozen BatchNorm and stem + stage 1, to start from the FCOS3D checkpoint
    (``model.encoder.weights=r101_dcn_fcos3d_pretrain.pth``; training refuses random weights)."""
    return WorldModelConfig(
        image_size=(900, 1600), grid=BEVGrid(nx=200, ny=200), occ_size=(200, 200, 16),
        encoder=EncoderConfig(depth=101, dcn=True, channels=256, stride=8, feature_levels=4,
                              view_transform="bevformer", bev_blocks=0,  # BEVFormer: no BEV ResNet
                              # BEVFormer's R101-DCN from FCOS3D: caffe style, frozen stem + stage 1, frozen
                              # BatchNorm; training needs model.encoder.weights (models.weights)
                              style="caffe", frozen_stages=1, norm_eval=True),
        mssm=MSSMConfig(embed_dim=512, hidden_dim=512, state_dim=64, memory_size=8, num_objects=32),
        decoder=DecoderConfig(channels=128, upsamples=4, occ_channels=16, policy_hidden=256),
    )


MODEL_PRESETS = {"debug": debug, "cpu": cpu, "paper": paper}


def preset(name: str) -> WorldModelConfig:
    if name not in MODEL_PRESETS:
        raise KeyError(f"unknown preset {name!r}; choose from {sorted(MODEL_PRESETS)}")
    return MODEL_PRESETS[name]()
