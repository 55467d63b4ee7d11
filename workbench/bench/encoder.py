"""``workbench bench train-encoder``: one MoCo training step vs the backbone's forward+backward alone.

Both are measured in the same run on the same batch (best of repeated calls, so load from other processes
disturbs them alike): ``backbone_s`` is forward+backward of the query backbone on one augmented view;
``step_s`` is the whole recipe step (two augmented views, query encoder forward+backward, momentum update, key
encoder forward, key gathering and enqueue, both losses, optimizer step). The key encoder's forward is work
a MoCo step must do on top of the backbone's forward+backward, so the step is also compared with
backbone forward+backward + a no-grad backbone forward (``step_over_backbone_plus_key_forward``). Also the step's parts, images/s
(frames per second through the step; each frame is seen as two views) and the process's peak memory.
"""

from __future__ import annotations

import dataclasses
import resource
import sys
import time

import torch

from workbench.models.encoder import EncoderConfig, SceneEncoder
from workbench.models.encoder_io import stored_size
from workbench.models.moco import MoCo, MoCoConfig, labelled_contrastive_loss
from workbench.train import data as D


def best_of(fn, min_seconds: float, min_calls: int = 5) -> tuple[float, int, None]:
    """Best wall time of ``fn`` over at least ``min_calls`` calls and ``min_seconds``."""
    best, calls, start = float("inf"), 0, time.perf_counter()
    while calls < min_calls or time.perf_counter() - start < min_seconds:
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
        calls += 1
    return best, calls, None


def _peak_rss_mb() -> float:
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024 / (1024 if sys.platform == "darwin" else 1)


def bench_train_encoder(model: EncoderConfig, moco_cfg: MoCoConfig, batch_size: int, min_seconds: float = 5.0,
                        device: str = "cpu", seed: int = 0) -> dict:
    """The ratio is about the full step: a recipe with ``freeze_backbone`` is measured with its backbone
    trainable (frozen, the recipe trains on cached features and has no backbone backward to compare with);
    ``frames`` > 1 is measured with stacked frames and the longer ego vector."""
    frozen = model.freeze_backbone
    model = dataclasses.replace(model, freeze_backbone=False, pretrained=None)
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    size = model.image_size_px
    s0 = stored_size(size, 0.1)
    images = torch.randint(0, 256, (batch_size, 1, model.in_channels, s0, s0), dtype=torch.uint8, generator=gen)
    ego = torch.rand(batch_size, model.ego_in_dim, generator=gen) * 10
    steer = torch.rand(batch_size, generator=gen) * 2 - 1
    brake = torch.rand(batch_size, generator=gen) < 0.3
    aug = D.AugmentConfig()
    enc = SceneEncoder(model)
    moco = MoCo(enc, model.token_dim, moco_cfg.queue_size, moco_cfg.momentum).to(device).train()
    opt = torch.optim.AdamW([p for p in enc.parameters() if p.requires_grad], lr=1e-4)
    xq, _, _ = D.augment(images, ego, steer, size, aug, gen)
    xq = xq.to(device)
    parts: dict[str, float] = {}

    def sync():
        if device == "cuda":
            torch.cuda.synchronize()

    def backbone_only():
        enc.backbone.zero_grad(set_to_none=True)
        enc.backbone(xq[:, 0]).float().sum().backward()
        sync()

    @torch.no_grad()
    def backbone_forward():
        enc.backbone(xq[:, 0])
        sync()

    def step():
        t0 = time.perf_counter()
        vq = D.augment(images, ego, steer, size, aug, gen)
        vk = D.augment(images, ego, steer, size, aug, gen)
        (a, b, c), (d, e, f) = [[t.to(device) for t in v] for v in (vq, vk)]
        t1 = time.perf_counter()
        q, keys = moco((a, b), (d, e), f, brake.to(device))
        sync()
        t2 = time.perf_counter()
        loss, _ = labelled_contrastive_loss(q, c, brake.to(device), keys, moco_cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sync()
        t3 = time.perf_counter()
        parts.update(augment_s=t1 - t0, forward_q_and_k_s=t2 - t1, loss_backward_step_s=t3 - t2)

    for fn in (backbone_only, step):  # warm-up
        fn()
    backbone_s, bn, _ = best_of(backbone_only, min_seconds)
    key_fwd_s, _, _ = best_of(backbone_forward, min_seconds / 2)
    best_parts: dict[str, float] = {}

    def timed_step():
        step()
        if not best_parts or sum(parts.values()) < sum(best_parts.values()):
            best_parts.update(parts)

    step_s, sn, _ = best_of(timed_step, min_seconds)
    peak = (torch.cuda.max_memory_allocated() / 2**20) if device == "cuda" else _peak_rss_mb()
    return {
        "device": device, "threads": torch.get_num_threads(), "batch_size": batch_size,
        "model": {"backbone": model.backbone, "image_size_px": size, "pooling": model.pooling,
                  "use_ego": model.use_ego, "vit_layers": model.vit_layers, "vit_width": model.vit_width,
                  "frames": model.frames, "recipe_freezes_backbone": frozen},
        "backbone_forward_backward_s": round(backbone_s, 5), "step_s": round(step_s, 5),
        "step_over_backbone": round(step_s / backbone_s, 3), "goal_step_over_backbone": 1.3,
        "backbone_forward_no_grad_s": round(key_fwd_s, 5),
        "step_over_backbone_plus_key_forward": round(step_s / (backbone_s + key_fwd_s), 3),
        "images_per_s": round(batch_size / step_s, 2), "backbone_images_per_s": round(batch_size / backbone_s, 2),
        "step_parts_s": {k: round(v, 5) for k, v in best_parts.items()},
        "calls": {"backbone": bn, "step": sn},
        "peak_memory_mb": round(peak, 1), "peak_memory_kind": "cuda allocated" if device == "cuda" else "process RSS",
    }
