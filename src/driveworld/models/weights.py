"""Backbone checkpoints in and out: torchvision, mmdet / mmdet3d (BEVFormer, UniAD) and DriveWorld's own layouts.

DriveWorld pre-trains the encoder that BEVFormer and UniAD fine-tune (paper Sec. 3.5), starting, as they do,
from the FCOS3D ResNet101-DCN (``r101_dcn_fcos3d_pretrain.pth``). ``ResNetBackbone``'s parameter names are
torchvision's and mmdet's ResNet names at once: ``conv1``, ``bn1``, ``layer{1..4}.{i}.conv{1,2,3}`` /
``bn{1,2,3}``, ``downsample.{0,1}``; a DCNv2 ``conv2`` is mmcv's ``ModulatedDeformConv2dPack``: ``conv2.weight``
(no bias) and its offset / mask branch ``conv2.conv_offset.{weight,bias}`` (27 channels for a 3x3 kernel:
2 x 9 interleaved (dy, dx) offsets then 9 mask logits, the order both mmcv and torchvision's ``deform_conv2d``
read). So the layouts differ only in a prefix and a container:

    torchvision   a plain state dict (+ ``fc.*``): .pth / .pt (``torch.load(weights_only=True)``) or .safetensors
    mmdet         ``{"state_dict": {"backbone.*": ...}, "meta": {...}}`` (single-stage detectors, FCOS3D)
    mmdet3d       the same under ``img_backbone.*`` (BEVFormer, UniAD, the DETR3D release of the FCOS3D file)
    driveworld    ``encoder.backbone.*`` in a checkpoint, ``backbone.*`` in ``export-encoder``'s safetensors

Files are read with ``weights_only=True`` or as safetensors: nothing is unpickled. mmcv's pre-2020 name of the
offset branch (``conv2_offset.*``) is renamed on the way in, as mmcv itself does.
"""

from __future__ import annotations

import io
import logging
import pickle
import re
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file
from torch import nn
from torchvision.models.resnet import Bottleneck

from driveworld.models.backbone import RESNET_SPECS, ResNetBackbone

if TYPE_CHECKING:
    from driveworld.models.build import EncoderConfig

log = logging.getLogger(__name__)

PREFIXES = {"encoder.backbone.": "driveworld", "img_backbone.": "mmdet3d", "backbone.": "mmdet / exported encoder",
            "": "torchvision"}
MMDET_PREFIX = "img_backbone."  # what export writes: BEVFormer / UniAD name their image backbone so
_LEGACY_OFFSET = re.compile(r"\.conv2_offset\.(weight|bias)$")
_OPTIONAL = (".conv_offset.", "num_batches_tracked")  # may be absent from a file: kept at their init


def _config_error(message: str) -> ValueError:
    from driveworld.config import ConfigError  # driveworld.config imports the model builders

    return ConfigError(message)


def read_tensors(path: str | Path) -> tuple[dict[str, torch.Tensor], dict]:
    """(tensors, meta) of a .safetensors file or a ``torch.save`` file, loaded with ``weights_only=True``.

    An mmdet-style container (``{"state_dict": ..., "meta": ...}``) is opened; meta is its ``meta`` dict plus
    ``"container": "state_dict"``, or a safetensors file's metadata. Raises ConfigError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise _config_error(f"{path}: no such weights file")
    if path.suffix == ".safetensors":
        try:
            with safe_open(str(path), "pt") as f:
                meta = dict(f.metadata() or {})
            return load_file(str(path)), meta
        except (SafetensorError, OSError) as err:
            raise _config_error(f"{path}: not a readable safetensors file ({err})") from None
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, OSError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise _config_error(f"{path}: not loadable with torch.load(weights_only=True) ({first}); re-save its "
                            "state_dict with torch.save in an environment you trust") from None
    meta: dict = {}
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        meta = {**(obj.get("meta") or {}), "container": "state_dict"}
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or not obj or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise _config_error(f"{path}: expected a state dict of tensors (or mmdet's {{'state_dict', 'meta'}})")
    if all(k.startswith("module.") for k in obj):  # saved from a DistributedDataParallel wrapper
        obj = {k.removeprefix("module."): v for k, v in obj.items()}
    return dict(obj), meta


def check_values(path: str | Path, state: dict[str, torch.Tensor], own: dict[str, torch.Tensor]) -> None:
    """ConfigError naming the first tensor of ``state`` that would load wrongly into ``own`` (the model's state
    dict, same names): a floating-point tensor of the model given by one of another kind (int8 / bool: a
    quantised or damaged file, which ``load_state_dict`` would silently cast), or a NaN / Inf value (a diverged
    run: every forward pass would then be NaN)."""
    for name, tensor in state.items():
        target = own.get(name)
        if target is None or not target.is_floating_point():
            continue  # integer buffers (num_batches_tracked) are counts
        if not tensor.is_floating_point():
            raise _config_error(f"{path}: tensor {name} is {str(tensor.dtype).removeprefix('torch.')}, expected a "
                                f"floating-point tensor like the model's {str(target.dtype).removeprefix('torch.')} "
                                "(a quantised or damaged file)")
        if not bool(torch.isfinite(tensor).all()):
            raise _config_error(f"{path}: tensor {name} holds NaN or Inf values (a diverged run, or a damaged file)")


def split_backbone(state: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], str, list[str]]:
    """(backbone tensors under ``ResNetBackbone`` names, the prefix they had, the file's other keys).

    The prefix is the first of ``PREFIXES`` whose ``conv1.weight`` is in ``state`` (torchvision's ``fc.*`` is
    dropped); no backbone gives ({}, "", all keys)."""
    for prefix in PREFIXES:
        if prefix + "conv1.weight" in state:
            sub, other = {}, []
            for k, v in state.items():
                if k.startswith(prefix) and not (prefix == "" and k.startswith("fc.")):
                    sub[_LEGACY_OFFSET.sub(r".conv2.conv_offset.\1", k[len(prefix):])] = v
                else:
                    other.append(k)
            return sub, prefix, other
    return {}, "", list(state)


def is_backbone_only(state: dict[str, torch.Tensor], meta: dict) -> bool:
    """Whether a file holds a bare ResNet (torchvision) or a detector (mmdet / mmdet3d) rather than a DriveWorld
    model or exported encoder, whose other parts (``neck.*``, ``view_transform.*`` ...) are DriveWorld's."""
    sub, prefix, other = split_backbone(state)
    if not sub or prefix == "encoder.backbone.":
        return False
    if prefix == "backbone.":  # export-encoder's safetensors, unless a detector's container or other parts
        ours = ("neck.", "view_transform.", "bev_net.", "prompt.")
        return meta.get("container") == "state_dict" or not all(k.startswith(ours) for k in other)
    return True


def _modules(names: list[str]) -> str:
    """'stem: 5, layer1: 30, ...' -- tensor counts per top-level module ('stem' for conv1 / bn1)."""
    counts: dict[str, int] = {}
    for name in names:
        top = name.split(".")[0]
        top = "stem" if top in ("conv1", "bn1") else top
        counts[top] = counts.get(top, 0) + 1
    return ", ".join(f"{k}: {v}" for k, v in counts.items()) or "none"


@dataclass
class BackboneLoad:
    """``loaded`` / ``missing`` (kept at init: DCN offsets) tensor names of the backbone; ``unexpected``: the
    file's keys that are not backbone (a detector's neck and heads); ``prefix``: the backbone's in the file."""

    loaded: list[str]
    missing: list[str]
    unexpected: list[str]
    prefix: str


def load_backbone(backbone: ResNetBackbone, path: str | Path, state: dict | None = None,
                  meta: dict | None = None) -> BackboneLoad:
    """Load a torchvision, mmdet, mmdet3d or DriveWorld backbone from ``path`` (``state`` / ``meta``: its already
    read ``read_tensors``). Only the DCN offset branches (zero init: a regular convolution) and
    ``num_batches_tracked`` may be absent; anything else that does not match -- another depth or width, DCN
    offsets for a backbone without DCN -- raises ConfigError. Logs loaded / missing / not used per module."""
    if state is None:
        state, meta = read_tensors(path)
    meta = meta or {}
    sub, prefix, other = split_backbone(state)
    if not sub:
        raise _config_error(f"{path}: no ResNet backbone: expected torchvision keys (conv1.weight, layer1.0...) "
                            f"or mmdet's under 'backbone.' / 'img_backbone.'; found {sorted(state)[:3]}")
    own = backbone.state_dict()
    unexpected = sorted(k for k in sub if k not in own)
    offsets = sorted({k.split(".")[0] for k in unexpected if ".conv_offset." in k})
    if offsets:
        raise _config_error(f"{path}: has DCN offsets in {', '.join(offsets)} but the backbone has no DCN there: "
                            "set model.encoder.dcn=true")
    missing = sorted(k for k in own if k not in sub)
    required = [k for k in missing if not any(s in k for s in _OPTIONAL)]
    wrong = [f"{k} {tuple(sub[k].shape)} vs {tuple(own[k].shape)}" for k in own if k in sub
             and sub[k].shape != own[k].shape]
    if unexpected or required or wrong:
        raise _config_error(
            f"{path}: not a ResNet-{backbone.depth} of base width {backbone.base_width} (model.encoder.depth / "
            f"base_width / dcn): {len(required)} missing {required[:3]}, {len(unexpected)} unexpected "
            f"{unexpected[:3]}, {len(wrong)} of other shapes {wrong[:3]}")
    check_values(path, sub, own)
    backbone.load_state_dict(sub, strict=False)
    where = f"{path} ({PREFIXES[prefix]} layout{f', prefix {prefix!r}' if prefix else ''})"
    log.info("backbone: loaded %d tensors from %s: %s", len(sub), where, _modules(list(sub)))
    log.info("backbone: missing %d (kept at their initialisation%s): %s", len(missing),
             ", DCN offsets start as a regular convolution" if any(".conv_offset." in k for k in missing) else "",
             _modules(missing))
    log.info("backbone: not used %d tensors of the file: %s", len(other),
             ", ".join(sorted({k.split('.')[0] for k in other})) or "none")
    _check_style(backbone, meta, path)
    if torch.equal(backbone.bn1.running_var, torch.ones_like(backbone.bn1.running_var)):
        log.warning("%s: the stem's BatchNorm statistics are at their initial values (mean 0, var 1): the file "
                    "looks untrained", path)
    return BackboneLoad(sorted(sub), missing, other, prefix)


def _check_style(backbone: ResNetBackbone, meta: dict, path: str | Path) -> None:
    """Warn when an mmcv checkpoint's config text names the other ``style`` than the backbone's."""
    text = meta.get("config")
    if not isinstance(text, str):
        return
    styles = set(re.findall(r"style\s*=\s*['\"](pytorch|caffe)['\"]", text))
    if len(styles) == 1 and backbone.style not in styles:
        log.warning("%s was trained with style=%r but model.encoder.style=%r: strides and input normalisation "
                    "differ; set model.encoder.style=%s", path, *styles, backbone.style, *styles)


def check_initialisation(cfg: EncoderConfig, init: str = "scratch") -> None:
    """Refuse to train a frozen backbone over random weights: with ``norm_eval`` every BatchNorm keeps its
    initial statistics (identity) and with ``frozen_stages`` >= 0 the stem stays random. Called at the start
    of ``pretrain`` / ``finetune`` (``init``: the downstream initialisation, which brings its own backbone);
    models built for benchmarks or tests are not checked."""
    switches = {"norm_eval": cfg.norm_eval, "frozen_stages": cfg.frozen_stages >= 0}
    frozen = [f"model.encoder.{k}" for k, on in switches.items() if on]
    if frozen and not cfg.weights and init == "scratch":
        raise _config_error(
            f"{' and '.join(frozen)} freeze the backbone, but it would start from random weights (every frozen "
            "BatchNorm at identity): pass --set model.encoder.weights=FILE (e.g. r101_dcn_fcos3d_pretrain.pth), or "
            "--set model.encoder.norm_eval=false model.encoder.frozen_stages=-1")


# --- encoders out -------------------------------------------------------------------------------------------


def architecture(state: dict[str, torch.Tensor]) -> dict:
    """depth, base_width and dcn_stages of a backbone state dict under ``ResNetBackbone`` names."""
    blocks = [len({k.split(".")[1] for k in state if k.startswith(f"layer{s}.")}) for s in (1, 2, 3, 4)]
    bottleneck = "layer1.0.conv3.weight" in state
    depth = next((d for d, (block, counts) in RESNET_SPECS.items()
                  if tuple(blocks) == counts and (block is Bottleneck) == bottleneck), None)
    if depth is None:
        raise ValueError(f"not a ResNet-18/34/50/101 backbone: {blocks} blocks per stage")
    dcn = sorted({int(k[5]) for k in state if ".conv_offset." in k})
    return {"depth": depth, "base_width": int(state["conv1.weight"].shape[0]), "dcn_stages": dcn}


def torchvision_state(state: dict[str, torch.Tensor], style: str = "pytorch") -> tuple[dict[str, torch.Tensor], str]:
    """(the state dict ``torchvision.models.resnetXX(weights=None)`` loads with strict=True, a note for the log).

    ``fc`` (1000 classes) comes from a fresh ``nn.Linear`` init, as torchvision's own: the encoder has no
    classifier. Raises ValueError where torchvision's ResNet cannot hold the backbone: DCN offsets, a width
    other than 64, or caffe style (stride on the 1x1 conv and BGR 0-255 input)."""
    arch = architecture(state)
    if arch["dcn_stages"]:
        raise ValueError(f"a ResNet-{arch['depth']}-DCN (DCNv2 in stages {arch['dcn_stages']}) cannot load strictly "
                         "into torchvision's ResNet: use --format mmdet")
    if arch["base_width"] != 64:
        raise ValueError(f"base width {arch['base_width']}: torchvision's ResNet has 64; use --format safetensors")
    if style != "pytorch":
        raise ValueError(f"a {style}-style backbone (stride on the 1x1 conv, BGR 0-255 input) does not compute "
                         "the same in torchvision's ResNet: use --format mmdet")
    expansion = 4 if "layer1.0.conv3.weight" in state else 1
    fc = nn.Linear(512 * expansion, 1000)
    out = OrderedDict((k, v.contiguous()) for k, v in state.items())
    out["fc.weight"], out["fc.bias"] = fc.weight.detach(), fc.bias.detach()
    return out, f"torchvision.models.resnet{arch['depth']}: fc.* written from a fresh init (the encoder has none)"


def mmdet_config(arch: dict, style: str) -> str:
    """The mmdet ``img_backbone`` config that builds the module these weights fit, as config text."""
    dcn, width = "", ""
    if arch["dcn_stages"]:
        stages = ", ".join(str(s in arch["dcn_stages"]) for s in (1, 2, 3, 4))
        dcn = f", dcn=dict(type='DCNv2', deform_groups=1, fallback_on_stride=False), stage_with_dcn=({stages})"
    if arch["base_width"] != 64:
        width = f", base_channels={arch['base_width']}, stem_channels={arch['base_width']}"
    return (f"img_backbone = dict(type='ResNet', depth={arch['depth']}, num_stages=4, out_indices=(1, 2, 3), "
            f"frozen_stages=1, norm_cfg=dict(type='BN2d', requires_grad=False), norm_eval=True, style='{style}'"
            f"{width}{dcn})")


def mmdet_checkpoint(state: dict[str, torch.Tensor], style: str, meta: dict) -> tuple[dict, str]:
    """({"state_dict": {"img_backbone.*": ...}, "meta": {...}}, a note for the log): the mmdet3d layout that
    BEVFormer / UniAD read with ``load_from`` (or ``init_cfg=dict(type='Pretrained', prefix='img_backbone.')``).
    ``meta["config"]`` is the matching ``img_backbone`` config; ``meta["driveworld"]`` says where it came from."""
    arch = architecture(state)
    weights = OrderedDict((MMDET_PREFIX + k, v.contiguous()) for k, v in state.items())
    config = mmdet_config(arch, style)
    return {"state_dict": weights, "meta": {"config": config, "driveworld": dict(meta)}}, config


def torch_bytes(obj: object) -> bytes:
    """``torch.save(obj)`` as bytes (to write atomically)."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def bevformer_mmdet_state(view: dict[str, torch.Tensor]) -> OrderedDict[str, torch.Tensor]:
    """A ``BEVFormerEncoder``'s state dict (its own names) -> BEVFormer's names in an mmdet3d checkpoint
    (``pts_bbox_head.bev_embedding``, ``.positional_encoding``, ``.transformer.{level,cams}_embeds`` and
    ``.transformer.encoder.layers.*``): the names match up to ``bevformer.MMDET_PREFIXES``' prefixes."""
    from driveworld.models.bevformer import MMDET_PREFIXES

    out = OrderedDict()
    for k, v in view.items():
        prefix = next((p for p in MMDET_PREFIXES if k.startswith(p)), None)
        if prefix is None:
            raise ValueError(f"view_transform.{k}: not a BEVFormer encoder tensor")
        out[MMDET_PREFIXES[prefix] + k[len(prefix):]] = v.contiguous()
    return out


def bevformer_from_mmdet(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The inverse of ``bevformer_mmdet_state``: the BEVFormer encoder tensors of an mmdet3d state dict under
    ``BEVFormerEncoder``'s names (the decoder, the detection branches and the backbone are left out)."""
    from driveworld.models.bevformer import MMDET_PREFIXES

    theirs = {v: k for k, v in MMDET_PREFIXES.items()}
    out = {}
    for k, v in state.items():
        prefix = next((p for p in theirs if k.startswith(p)), None)
        if prefix is not None:
            out[theirs[prefix] + k[len(prefix):]] = v
    return out
