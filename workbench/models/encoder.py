"""The scene encoder: camera image(s) + 9-value ego state -> a scene token (g_act ⊕ g_acc [⊕ g_dec]).

::

    images [B, (V,) 3F, H, W] -> backbone patch features [B, V*T, C] -> pooling (max | attention | flatten)
                                                                               -> scene 256
    ego_state [B, 9 + 3(F-1)]  -> MLP -> ego 256
    concat(scene, ego)        -> g_act (128, L2-normalised) ⊕ g_acc (128, L2-normalised)
                                 [⊕ g_dec (decision_dim, L2-normalised)] = token [B, token_dim]

``decision_dim`` > 0 adds a third head, g_dec, trained on the memory bank's decision S (same decision =
positives): the memory retrieves by the whole token, so the decision of a retrieved experience is what the
token must bring together. ``decision_dim=0`` is the two-space encoder (token 2 x head_dim, the same weights).

Backbones (torchvision, random init unless ``pretrained`` names a local file or folder; nothing is downloaded):
``vit_small`` (a ``VisionTransformer`` of ``vit_layers`` x ``vit_width``, for CPU at 112-128 px), ``vit_b_16``
(the GPU recipe), ``resnet18`` / ``resnet50`` (layer-4 cells as patch tokens). Several cameras share the
backbone and their patch tokens are pooled together. ``use_ego=false`` and ``pooling`` give the paper's
ablation rows. ``freeze_backbone`` keeps the backbone fixed (and in eval mode) so the recipe can cache its
patch features once (:meth:`SceneEncoder.from_patches` takes them). ``frames=2`` also feeds the previous
frame (its RGB stacked as 3 more channels, the velocity changes since it appended to the ego vector): braking follows
the speed change and the closing speed, which one frame does not show.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from workbench.errors import ConfigError

log = logging.getLogger(__name__)

BACKBONES = ("vit_small", "vit_b_16", "resnet18", "resnet50")
POOLINGS = ("max", "attention", "flatten")
DECISION_INPUTS = ("fused", "ego")
EGO_DIM = 9  # workbench.logs.schema.EGO_STATE_DIM: command one-hot (6), vx, vy, speed (m/s)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class EncoderConfig:
    """Architecture of the scene encoder (saved in every checkpoint, so a run rebuilds its model alone)."""

    backbone: str = "vit_small"  # vit_small | vit_b_16 | resnet18 | resnet50
    image_size_px: int = 128  # square input side (the recipe resizes frames to it)
    patch_size_px: int = 16  # ViT patch side
    vit_layers: int = 4  # vit_small only
    vit_width: int = 128
    vit_heads: int = 4
    vit_mlp_dim: int = 512
    pooling: str = "max"  # max | attention (a learned query) | flatten (the patch grid, see FlattenPool)
    flatten_dim: int = 16  # pooling=flatten: per-patch width before the grid is flattened
    scene_dim: int = 256
    use_ego: bool = True
    ego_dim: int = 256
    head_dim: int = 128  # per space (ACT, ACC)
    decision_dim: int = 0  # width of the decision head g_dec appended to the token (0: none)
    # What g_dec reads: fused (scene ⊕ ego features, as g_act / g_acc) | ego (the ego features alone: the
    # decision without the image features, which a frozen random backbone gives only as episode look-alikes)
    decision_input: str = "fused"
    pretrained: str | None = None  # local safetensors / torchvision state dict (file or folder) for the backbone
    freeze_backbone: bool = False
    speed_scale_mps: float = 10.0  # ego velocities are divided by this before the MLP
    # 1: this frame; 2: also the previous record of the episode (0.5 s earlier at 2 Hz), its image stacked as
    # 3 more input channels and the change of vx, vy, speed since it appended to the ego vector
    # (train.data.temporal_inputs), divided by delta_scale_mps (changes are ~10x smaller than speeds).
    frames: int = 1
    delta_scale_mps: float = 1.0

    def validate(self) -> None:
        if self.backbone not in BACKBONES:
            raise ConfigError(f"model.backbone {self.backbone!r} is not one of {BACKBONES}")
        if self.pooling not in POOLINGS:
            raise ConfigError(f"model.pooling {self.pooling!r} is not one of {POOLINGS}")
        if self.backbone.startswith("vit") and self.image_size_px % self.patch_size_px:
            raise ConfigError(f"model.image_size_px {self.image_size_px} is not a multiple of patch_size_px "
                              f"{self.patch_size_px}")
        if min(self.scene_dim, self.ego_dim, self.head_dim, self.image_size_px) < 1:
            raise ConfigError("model dimensions must be positive")
        if self.frames not in (1, 2):
            raise ConfigError(f"model.frames must be 1 or 2, got {self.frames}")
        if self.decision_dim < 0:
            raise ConfigError(f"model.decision_dim must be >= 0 (0: no decision head), got {self.decision_dim}")
        if self.decision_input not in DECISION_INPUTS:
            raise ConfigError(f"model.decision_input {self.decision_input!r} is not one of {DECISION_INPUTS}")
        if self.decision_input == "ego" and not self.use_ego:
            raise ConfigError("model.decision_input=ego needs model.use_ego=true")

    @property
    def token_dim(self) -> int:
        return 2 * self.head_dim + self.decision_dim

    @property
    def in_channels(self) -> int:
        return 3 * self.frames

    @property
    def ego_in_dim(self) -> int:
        return EGO_DIM + 3 * (self.frames - 1)


class PatchBackbone(nn.Module):
    """A torchvision backbone returning patch tokens [B, T, C] (``out_dim`` = C)."""

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        import torchvision.models as tvm
        from torchvision.models.vision_transformer import VisionTransformer

        self.kind = "vit" if cfg.backbone.startswith("vit") else "resnet"
        if cfg.backbone == "vit_small":
            net = VisionTransformer(image_size=cfg.image_size_px, patch_size=cfg.patch_size_px,
                                    num_layers=cfg.vit_layers, num_heads=cfg.vit_heads, hidden_dim=cfg.vit_width,
                                    mlp_dim=cfg.vit_mlp_dim)
        elif cfg.backbone == "vit_b_16":
            net = tvm.vit_b_16(weights=None, image_size=cfg.image_size_px)
        else:
            net = getattr(tvm, cfg.backbone)(weights=None)
        if self.kind == "vit":
            net.heads = nn.Identity()  # classification head unused
            self.out_dim = net.hidden_dim
            if cfg.in_channels != 3:
                c = net.conv_proj
                net.conv_proj = nn.Conv2d(cfg.in_channels, c.out_channels, c.kernel_size, c.stride)
                fan_in = cfg.in_channels * c.kernel_size[0] * c.kernel_size[1]  # as VisionTransformer's init
                nn.init.trunc_normal_(net.conv_proj.weight, std=(1.0 / fan_in) ** 0.5)
                nn.init.zeros_(net.conv_proj.bias)
        else:
            net.fc = nn.Identity()
            self.out_dim = net.inplanes
            if cfg.in_channels != 3:
                net.conv1 = nn.Conv2d(cfg.in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = self.net
        if self.kind == "vit":
            t = n._process_input(x)
            t = torch.cat([n.class_token.expand(t.shape[0], -1, -1), t], dim=1)
            return n.encoder(t)[:, 1:]
        t = n.maxpool(n.relu(n.bn1(n.conv1(x))))
        t = n.layer4(n.layer3(n.layer2(n.layer1(t))))
        return t.flatten(2).transpose(1, 2)


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    if path.is_dir():
        files = sorted(path.glob("*.safetensors")) or sorted(path.glob("*.pth")) + sorted(path.glob("*.pt"))
        if not files:
            raise ConfigError(f"{path}: no *.safetensors, *.pth or *.pt weights in this folder")
        path = files[0]
    if not path.exists():
        raise ConfigError(f"{path}: no such pretrained weights file")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    sd = torch.load(path, map_location="cpu", weights_only=True)
    return sd.get("state_dict", sd) if isinstance(sd, dict) else sd


def load_backbone_weights(backbone: PatchBackbone, path: str | Path, image_size_px: int, patch_size_px: int) -> None:
    """Load a local state dict into ``backbone.net`` (classifier keys ignored; a ViT position embedding is
    interpolated to ``image_size_px``). Missing or mis-shaped backbone keys are errors naming the file."""
    path = Path(path)
    sd = {k.removeprefix("backbone.net.").removeprefix("backbone.").removeprefix("module."): v
          for k, v in _read_state_dict(path).items()}
    sd = {k: v for k, v in sd.items() if not k.startswith(("heads.", "fc."))}
    if backbone.kind == "vit" and "encoder.pos_embedding" in sd:
        want = backbone.net.encoder.pos_embedding.shape
        if sd["encoder.pos_embedding"].shape != want:
            from torchvision.models.vision_transformer import interpolate_embeddings

            sd = interpolate_embeddings(image_size_px, patch_size_px, sd)
    own = backbone.net.state_dict()
    for k in ("conv_proj.weight", "conv1.weight"):  # RGB weights for stacked frames: tiled, scaled by 1/frames
        if k in sd and k in own and sd[k].shape[1] == 3 and own[k].shape[1] % 3 == 0 and own[k].shape[1] > 3:
            f = own[k].shape[1] // 3
            sd[k] = sd[k].repeat(1, f, 1, 1) / f
    bad = [k for k, v in sd.items() if k in own and own[k].shape != v.shape]
    missing = [k for k in own if k not in sd]
    if bad or missing:
        raise ConfigError(f"{path}: weights do not fit the backbone (missing {missing[:5]}, "
                          f"shape mismatch {bad[:5]})")
    backbone.net.load_state_dict({k: v for k, v in sd.items() if k in own})
    log.info("loaded backbone weights from %s", path)


class AttentionPool(nn.Module):
    """One learned query attends over the patch tokens."""

    def __init__(self, dim: int, heads: int = 4):
        super().__init__()
        self.query = nn.Parameter(torch.randn(1, 1, dim) * dim ** -0.5)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm = nn.LayerNorm(dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        out, _ = self.attn(self.query.expand(tokens.shape[0], -1, -1), tokens, tokens, need_weights=False)
        return self.norm(out[:, 0])


class FlattenPool(nn.Module):
    """Keeps the patch layout (where the road bends, where the lead car is), which max or attention pooling
    discards: each patch -> ``flatten_dim``, the grid of one camera flattened -> ``dim``; cameras max-pooled."""

    def __init__(self, in_dim: int, n_patches: int, dim: int, flatten_dim: int):
        super().__init__()
        self.n_patches = n_patches
        self.squeeze = nn.Linear(in_dim, flatten_dim)
        self.grid = nn.Linear(n_patches * flatten_dim, dim)
        self.norm = nn.LayerNorm(dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        b, vt, _ = tokens.shape
        if vt % self.n_patches:
            raise ValueError(f"pooling=flatten expects a multiple of {self.n_patches} patch tokens, got {vt}")
        t = self.squeeze(tokens).reshape(b, vt // self.n_patches, -1)
        return self.norm(self.grid(t)).max(dim=1).values


def n_patches(cfg: EncoderConfig) -> int:
    """Patch tokens per camera image of the backbone."""
    if cfg.backbone.startswith("vit"):
        return (cfg.image_size_px // cfg.patch_size_px) ** 2
    side = cfg.image_size_px
    for _ in range(5):  # resnet: stride-2 stem, max-pool, layers 2-4
        side = (side + 1) // 2
    return side * side


def _mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


class SceneEncoder(nn.Module):
    """Images (+ ego state) -> token [B, token_dim]: L2-normalised g_act ⊕ g_acc (⊕ g_dec with decision_dim)."""

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        self.backbone = PatchBackbone(cfg)
        if cfg.pretrained:
            load_backbone_weights(self.backbone, cfg.pretrained, cfg.image_size_px, cfg.patch_size_px)
        if cfg.freeze_backbone:
            self.backbone.requires_grad_(False)
        if cfg.pooling == "flatten":
            self.proj = FlattenPool(self.backbone.out_dim, n_patches(cfg), cfg.scene_dim, cfg.flatten_dim)
        else:
            self.proj = nn.Linear(self.backbone.out_dim, cfg.scene_dim)
        self.pool = AttentionPool(cfg.scene_dim) if cfg.pooling == "attention" else None
        self.ego = _mlp(cfg.ego_in_dim, cfg.ego_dim, cfg.ego_dim) if cfg.use_ego else None
        fused = cfg.scene_dim + (cfg.ego_dim if cfg.use_ego else 0)
        self.g_act = _mlp(fused, cfg.scene_dim, cfg.head_dim)
        self.g_acc = _mlp(fused, cfg.scene_dim, cfg.head_dim)
        # Registered only when used, so a two-space encoder keeps exactly its state_dict keys.
        dec_in = cfg.ego_dim if cfg.decision_input == "ego" else fused
        self.g_dec = _mlp(dec_in, cfg.scene_dim, cfg.decision_dim) if cfg.decision_dim else None
        f = cfg.frames
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN * f).view(1, 3 * f, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD * f).view(1, 3 * f, 1, 1), persistent=False)

    def train(self, mode: bool = True) -> SceneEncoder:
        super().train(mode)
        if self.cfg.freeze_backbone:
            self.backbone.eval()  # frozen: no dropout, BatchNorm statistics stay as loaded
        return self

    def patch_features(self, images: torch.Tensor) -> torch.Tensor:
        """``images`` float [B, 3F, H, W] or [B, V, 3F, H, W] in [0, 1] (F = ``frames``, this frame first)
        -> patch tokens [B, V*T, C]."""
        if images.dim() == 4:
            images = images[:, None]
        b, v = images.shape[:2]
        x = (images.flatten(0, 1) - self.pixel_mean) / self.pixel_std
        t = self.backbone(x)
        return t.reshape(b, v * t.shape[1], t.shape[2])

    def from_patches(self, patches: torch.Tensor, ego_state: torch.Tensor | None) -> torch.Tensor:
        """Patch tokens [B, T, C] (+ ego [B, 9 + 3 (F - 1)]) -> token [B, token_dim]."""
        t = self.proj(patches.float())
        if self.cfg.pooling == "flatten":
            scene = t  # FlattenPool already gave [B, scene_dim]
        else:
            scene = self.pool(t) if self.pool is not None else t.max(dim=1).values
        feats = [scene]
        ego = None
        if self.ego is not None:
            if ego_state is None:
                raise ValueError("this encoder uses the ego state (model.use_ego=true) but none was given")
            e = ego_state.float().clone()
            e[:, 6:9] = e[:, 6:9] / self.cfg.speed_scale_mps
            e[:, 9:] = e[:, 9:] / self.cfg.delta_scale_mps  # frames=2: velocity changes since the previous record
            ego = self.ego(e)
            feats.append(ego)
        h = torch.cat(feats, dim=1)
        heads = [F.normalize(self.g_act(h), dim=1), F.normalize(self.g_acc(h), dim=1)]
        if self.g_dec is not None:
            heads.append(F.normalize(self.g_dec(ego if self.cfg.decision_input == "ego" else h), dim=1))
        return torch.cat(heads, dim=1)

    def forward(self, images: torch.Tensor, ego_state: torch.Tensor | None = None) -> torch.Tensor:
        if self.cfg.freeze_backbone:
            with torch.no_grad():
                patches = self.patch_features(images)
        else:
            patches = self.patch_features(images)
        return self.from_patches(patches, ego_state)


def token_slices(head_dim: int, token_dim: int) -> dict[str, slice]:
    """Where each space lies in a token: ``{"act", "acc"}`` and, when the token is longer than 2 x head_dim,
    ``"dec"`` (the decision head, the rest of it)."""
    if token_dim < 2 * head_dim:
        raise ValueError(f"a token of {token_dim} values has no two heads of {head_dim}")
    out = {"act": slice(0, head_dim), "acc": slice(head_dim, 2 * head_dim)}
    if token_dim > 2 * head_dim:
        out["dec"] = slice(2 * head_dim, token_dim)
    return out


def split_token(token: Any, head_dim: int | None = None) -> tuple[Any, ...]:
    """(g_act, g_acc) of tokens [..., token_dim], then g_dec when the token has one (torch or numpy).
    ``head_dim`` None: a two-space token, halved."""
    d = token.shape[-1]
    slices = token_slices(d // 2 if head_dim is None else head_dim, d)
    return tuple(token[..., sl] for sl in slices.values())


def build_encoder(cfg: EncoderConfig) -> SceneEncoder:
    return SceneEncoder(cfg)
