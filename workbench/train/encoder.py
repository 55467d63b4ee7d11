"""Recipe ``scene_encoder``: the dual-space (ACT / ACC) MoCo training of :class:`SceneEncoder`, with an optional
third space for the memory bank's decision (``model.decision_dim`` > 0, ``moco.lambda_dec``; the set's
``decision`` column).

``workbench train recipes/scene_encoder_cpu.yaml [key=value ...]`` (multi-GPU: ``torchrun --nproc_per_node N
-m workbench.cli train ...``). Data: a built contrastive set (``data.dataset``), class-balanced sampling by the
builder's ``weight`` column, two independently augmented views per frame (the query view for the encoder,
the key view for the momentum encoder), labels per view. One checkpoint per epoch (and every
``run.checkpoint_every_steps``) holds the model, momentum encoder, queue, optimizer, scheduler, augmentation
RNG and the sampler position, so a resumed run's loss curve equals an uninterrupted one. At the end the query
encoder goes to ``RUN/encoder.safetensors`` + ``RUN/encoder.yaml`` + ``RUN/preprocess.yaml``
(:mod:`workbench.models.encoder_io` reads the folder back).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from workbench.agent.positives import acc_positive_mask, act_positive_mask, steer_bin
from workbench.errors import ConfigError
from workbench.fileio import atomic_path, write_bytes_atomic
from workbench.models.encoder import EncoderConfig, SceneEncoder, token_slices
from workbench.models.encoder_io import (
    Preprocess,
    center_crop,
    embed_images,
    save_encoder,
    stored_size,
    temporal_ego,
    temporal_inputs,
)
from workbench.models.moco import MoCo, MoCoConfig, labelled_contrastive_loss
from workbench.train import data as D
from workbench.train.harness import Run, RunConfig

log = logging.getLogger(__name__)


@dataclass
class DataConfig:
    dataset: str = ""  # a contrastive set folder (workbench build contrastive --out)
    train_split: str = "train"
    val_split: str = "val"  # "" for none; used for the per-epoch retrieval check
    weighted_sampling: bool = True  # draw by the builder's class-balancing weight column
    check_hashes: bool = True  # verify every file of the set against its manifest's sha256 (sizes always)
    val_max_queries: int = 300  # per-epoch P@1 check (0: off): queries from val, bank from train
    val_max_bank: int = 1500
    cache_patch_features: bool = True  # with model.freeze_backbone: backbone features computed once (RUN/cache/)
    # A fraction of the training split's episodes kept out of training (0: none). They replace val_split as
    # the per-epoch check's queries, so that select_by can pick an epoch without seeing the test queries.
    holdout_episodes: float = 0.0
    # "": keep the last epoch. acc | act | act_balanced | mean (of act_balanced and acc) | decision (the
    # whole-token exemplar decision agreement at k=3) | memory (mean of act_balanced, acc and decision):
    # RUN/encoder.safetensors is the epoch best on the hold-out by that (the last epoch goes to RUN/last/)
    select_by: str = ""
    # Train without the records that repeat their episode's previous one (train.data.near_duplicate_mask: same
    # labels and decision, ego state within near_duplicate_ego); the checks keep every record.
    drop_near_duplicates: bool = False
    near_duplicate_ego: float = 0.05

    def validate(self) -> None:
        if not 0.0 <= self.holdout_episodes < 1.0:
            raise ConfigError(f"data.holdout_episodes {self.holdout_episodes} must be in [0, 1)")
        if self.select_by not in SELECT_BY:
            raise ConfigError(f"data.select_by {self.select_by!r} is not one of {sorted(SELECT_BY)}")
        if self.select_by and (self.holdout_episodes <= 0 or self.val_max_queries <= 0):
            raise ConfigError("data.select_by needs data.holdout_episodes > 0 and data.val_max_queries > 0: "
                              "picking an epoch on val_split would tune on the test queries")


#: data.select_by -> the per-epoch metric it maximises ("" keeps the last epoch)
SELECT_BY = {"": None, "acc": ("val_p_at_1_acc",), "act": ("val_p_at_1_act",),
             "act_balanced": ("val_p_at_1_act_balanced",), "mean": ("val_p_at_1_act_balanced", "val_p_at_1_acc"),
             "decision": ("val_agreement_k3_dec",),
             "memory": ("val_p_at_1_act_balanced", "val_p_at_1_acc", "val_agreement_k3_dec")}
#: Exemplars per query of the per-epoch decision check (the fast system's k).
CHECK_K = 3


@dataclass
class OptimConfig:
    optimizer: str = "sgd"  # sgd | adamw
    lr: float = 0.03
    momentum: float = 0.9
    weight_decay: float = 1e-4
    batch_size: int = 128
    epochs: int = 12
    schedule: str = "cosine"  # cosine | constant
    warmup_steps: int = 0

    def validate(self) -> None:
        if self.optimizer not in ("sgd", "adamw") or self.schedule not in ("cosine", "constant"):
            raise ConfigError("optim.optimizer must be sgd|adamw and optim.schedule cosine|constant")
        if self.batch_size < 1 or self.epochs < 1:
            raise ConfigError("optim.batch_size and optim.epochs must be >= 1")


@dataclass
class Config:
    recipe: str = "scene_encoder"
    run: RunConfig = field(default_factory=lambda: RunConfig(output_dir="runs/scene_encoder"))
    data: DataConfig = field(default_factory=DataConfig)
    model: EncoderConfig = field(default_factory=EncoderConfig)
    moco: MoCoConfig = field(default_factory=MoCoConfig)
    augment: D.AugmentConfig = field(default_factory=D.AugmentConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)


def _optimizer(params, cfg: OptimConfig) -> torch.optim.Optimizer:
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)


def _schedule(opt: torch.optim.Optimizer, cfg: OptimConfig, total_steps: int):
    def factor(step: int) -> float:
        if step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        if cfg.schedule == "constant":
            return 1.0
        t = (step - cfg.warmup_steps) / max(1, total_steps - cfg.warmup_steps)
        return 0.5 * (1.0 + math.cos(math.pi * min(t, 1.0)))

    return torch.optim.lr_scheduler.LambdaLR(opt, factor)


def quick_p_at_1(q_tok: np.ndarray, q_rows: D.FrameRows, b_tok: np.ndarray, b_rows: D.FrameRows,
                 sigma: float, head_dim: int | None = None) -> dict[str, float]:
    """Per-epoch check: P@1 per space (top-1 by each space's own head of the token, other episodes only); with
    decisions in both row sets also the whole token's (what the memory retrieves by) decision P@1 and exemplar
    agreement at k=3. ``head_dim`` None: a two-space token, halved."""
    slices = token_slices(q_tok.shape[1] // 2 if head_dim is None else head_dim, q_tok.shape[1])
    same = np.asarray(q_rows.groups)[:, None] == np.asarray(b_rows.groups)[None, :]
    out = {}
    for name in ("act", "acc"):
        sl = slices[name]
        sims = q_tok[:, sl] @ b_tok[:, sl].T
        sims[same] = -np.inf
        top = sims.argmax(1)
        if name == "act":
            hit = act_positive_mask(q_rows.steer, b_rows.steer[top], sigma, pairwise=False)
            bins = steer_bin(q_rows.steer, 20)  # as the eval's balanced P@1: mean over steer bins
            out["val_p_at_1_act_balanced"] = float(np.mean([hit[bins == k].mean() for k in np.unique(bins)]))
        else:
            hit = acc_positive_mask(q_rows.brake_on, b_rows.brake_on[top], pairwise=False)
        out[f"val_p_at_1_{name}"] = float(np.mean(hit))
    if q_rows.has_decisions and b_rows.has_decisions:
        known = q_rows.decision >= 0
        sims = q_tok @ b_tok.T
        sims[same] = -np.inf
        k = min(CHECK_K, sims.shape[1])
        top = np.argsort(-sims, axis=1, kind="stable")[:, :k]
        agree = b_rows.decision[top] == q_rows.decision[:, None]
        out["val_p_at_1_dec"] = float(agree[known, 0].mean()) if known.any() else 0.0
        out["val_agreement_k3_dec"] = float(agree[known].mean()) if known.any() else 0.0
    return out


def _subsample(n_rows: int, n: int, seed: int) -> np.ndarray:
    if n <= 0 or n_rows <= n:
        return np.arange(n_rows)
    return np.sort(np.random.default_rng(seed).choice(n_rows, n, replace=False))


def _decisions(rows: D.FrameRows, idx) -> torch.Tensor | None:
    return None if rows.decision is None else torch.as_tensor(rows.decision[idx])


def _batch(images, rows, prev, idx, cfg: Config, gen, device):
    """Query and key views of one batch, with per-view labels: (image, ego, steer, decision or None) each,
    and the brake flags (no view changes them)."""
    ims, ego = temporal_inputs(images, rows.ego, idx, prev, cfg.model.frames)
    steer = torch.as_tensor(rows.steer[idx])
    brake = torch.as_tensor(rows.brake_on[idx])
    dec = _decisions(rows, idx)
    size = cfg.model.image_size_px
    views = []
    for _ in range(2):  # query, key
        x, e, st, flip = D.augment_view(ims, ego, steer, size, cfg.augment, gen)
        d = None if dec is None else D.augment_decisions(dec, flip).to(device)
        views.append([x.to(device), e.to(device), st.to(device), d])
    return views[0], views[1], brake.to(device)


def patch_cache(encoder: SceneEncoder, images_u8: torch.Tensor, path: Path, device, batch_size: int = 64,
                prev: np.ndarray | None = None) -> torch.Tensor:
    """Frozen-backbone patch features [N, T, C] (float16) of center-cropped frames, computed once into
    ``path`` (.npy) and memory-mapped on later runs, so only pooling, ego MLP and heads train."""
    if path.exists():
        return torch.from_numpy(np.load(path, mmap_mode="r")[:].copy())

    size = encoder.cfg.image_size_px
    feats = []
    with torch.no_grad():
        encoder.eval()
        for s in range(0, len(images_u8), batch_size):
            ims, _ = temporal_inputs(images_u8, np.zeros((len(images_u8), 9), np.float32),
                                       np.arange(s, min(s + batch_size, len(images_u8))), prev, encoder.cfg.frames)
            x = center_crop(ims, size).float().div(255).to(device)
            feats.append(encoder.patch_features(x).half().cpu())
    out = torch.cat(feats)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.save(fh, out.numpy())
    return out


def _setup(cfg: Config, run: Run, n_rows: int):
    """Model (MoCo, DDP-wrapped when distributed), optimizer, schedule, augmentation RNG, total steps."""
    device = run.device
    moco = MoCo(SceneEncoder(cfg.model), cfg.model.token_dim, cfg.moco.queue_size, cfg.moco.momentum,
                decisions=cfg.model.decision_dim > 0).to(device)
    model = moco
    if run.world_size > 1:
        if device.type == "cuda":
            moco = torch.nn.SyncBatchNorm.convert_sync_batchnorm(moco)
        model = torch.nn.parallel.DistributedDataParallel(moco, broadcast_buffers=False)
    opt = _optimizer([p for p in moco.encoder_q.parameters() if p.requires_grad], cfg.optim)
    n_batches = len(D.rank_batches(torch.arange(n_rows), cfg.optim.batch_size, run.rank, run.world_size))
    total = n_batches * cfg.optim.epochs
    sched = _schedule(opt, cfg.optim, total)
    gen = torch.Generator().manual_seed(cfg.run.seed * 7919 + run.rank)
    return moco, model, opt, sched, gen, total


def _validate(moco: MoCo, val, cfg: Config, run: Run, step: int, epoch: int) -> dict[str, float]:
    """Per-epoch P@1 of val (or hold-out) queries against a sample of the train bank. On val_split it is only
    a progress signal: the eval's queries are the same split, so picking epochs by it would tune on them."""
    (vr, vi, vp, vidx), (br, bi, bp, bidx) = val
    qt = embed_images(moco.encoder_q, vi, vr.ego, device=run.device, prev=vp, index=vidx)
    bt = embed_images(moco.encoder_q, bi, br.ego, device=run.device, prev=bp, index=bidx)
    m = quick_p_at_1(qt, vr.subset(vidx), bt, br.subset(bidx), cfg.moco.sigma_act, cfg.model.head_dim)
    run.log(step, m, epoch=epoch)
    log.info("epoch %d: %s", epoch, {k: round(v, 3) for k, v in m.items()})
    return m


def train(cfg: Config, run: Run) -> dict:
    """Train the scene encoder in ``run``; returns a summary (steps, last metrics, output paths)."""
    ds_dir = cfg.data.dataset
    if not ds_dir:
        raise ConfigError("data.dataset: name the contrastive set to train on (data.dataset=DIR)")
    rows = D.load_contrastive_split(ds_dir, cfg.data.train_split, check_hashes=cfg.data.check_hashes)
    if cfg.model.decision_dim > 0 and not rows.has_decisions:
        raise ConfigError(f"model.decision_dim={cfg.model.decision_dim} trains on the set's decision column, and "
                          f"{ds_dir}:{cfg.data.train_split} has none (rebuild it with workbench build contrastive)")
    if SELECT_BY[cfg.data.select_by] and "val_agreement_k3_dec" in SELECT_BY[cfg.data.select_by] \
            and not rows.has_decisions:
        raise ConfigError(f"data.select_by={cfg.data.select_by} scores decisions; {ds_dir} has no decision column")
    sigma_source = "moco.sigma_act" if cfg.moco.sigma_act is not None else "dataset manifest"
    cfg = dataclasses.replace(cfg, moco=dataclasses.replace(
        cfg.moco, sigma_act=cfg.moco.sigma_act if cfg.moco.sigma_act is not None else rows.sigma_act))
    s0 = stored_size(cfg.model.image_size_px, cfg.augment.crop_margin)
    preprocess = Preprocess(crop_margin=cfg.augment.crop_margin)
    images = D.decode_images(rows, s0, progress=run.is_main and run.run_cfg.progress)
    prev = rows.prev_index if cfg.model.frames > 1 else None
    held = (D.holdout_mask(rows.groups, cfg.data.holdout_episodes) if cfg.data.holdout_episodes > 0
            else np.zeros(len(rows), dtype=bool))
    kept_idx = np.flatnonzero(~held)  # the training episodes' rows (all of them without a hold-out)
    train_idx = kept_idx  # the rows training draws from
    if cfg.data.drop_near_duplicates:
        train_idx = kept_idx[~D.near_duplicate_mask(rows, ego_tol=cfg.data.near_duplicate_ego)[kept_idx]]
    val = None
    if cfg.data.val_max_queries > 0 and (held.any() or cfg.data.val_split):
        bank = (rows, images, prev, kept_idx[_subsample(len(kept_idx), cfg.data.val_max_bank, cfg.run.seed + 1)])
        if held.any():
            hold_idx = np.flatnonzero(held)
            val = ((rows, images, prev, hold_idx[_subsample(len(hold_idx), cfg.data.val_max_queries, cfg.run.seed)]),
                   bank)
        else:
            vrows = D.load_contrastive_split(ds_dir, cfg.data.val_split, check_hashes=False)  # checked just above
            val = ((vrows, D.decode_images(vrows, s0), vrows.prev_index if prev is not None else None,
                    _subsample(len(vrows), cfg.data.val_max_queries, cfg.run.seed)), bank)
    moco, model, opt, sched, gen, total = _setup(cfg, run, len(train_idx))
    cached = None
    if cfg.model.freeze_backbone and cfg.data.cache_patch_features:
        cached = patch_cache(moco.encoder_q, images, run.dir / "cache" / f"patches-{cfg.data.train_split}.npy",
                             run.device, prev=prev)
    step, epoch, start_batch = 0, 0, 0
    best: dict = {"epoch": None, "score": -math.inf}  # data.select_by's best epoch so far
    state = run.load_checkpoint()
    if state is not None:
        moco.load_state_dict(state["moco"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        gen.set_state(state["augment_rng"])
        step, epoch, start_batch = state["step"], state["epoch"], state["batch_in_epoch"]
        best = state.get("best", best)

    def checkpoint(ep: int, b: int) -> None:
        run.save_checkpoint({"moco": moco.state_dict(), "optimizer": opt.state_dict(),
                             "scheduler": sched.state_dict(), "augment_rng": gen.get_state(),
                             "epoch": ep, "batch_in_epoch": b, "model_config": cfg.model, "best": best}, step)

    bar, last, stop = run.progress(total, initial=step), {}, False
    moco.train()
    weights = rows.weight if cfg.data.weighted_sampling else None
    while epoch < cfg.optim.epochs and not stop:
        order = torch.as_tensor(train_idx)[D.epoch_order(len(train_idx), None if weights is None else
                                                         weights[train_idx], cfg.run.seed, epoch)]
        batches = D.rank_batches(order, cfg.optim.batch_size, run.rank, run.world_size)
        for b in range(start_batch, len(batches)):
            last = _step(model, moco, opt, sched, cfg, (rows, images, prev), cached, batches[b].numpy(), gen,
                         run.device)
            step += 1
            bar.update(1)
            bar.set_postfix(loss=f"{last['loss']:.3f}")
            if step % cfg.run.log_every_steps == 0:
                run.log(step, {**last, "lr": sched.get_last_lr()[0]}, epoch=epoch)
            stop = bool(cfg.run.max_steps and step >= cfg.run.max_steps)
            if (cfg.run.checkpoint_every_steps and step % cfg.run.checkpoint_every_steps == 0) or stop:
                checkpoint(epoch, b + 1) if b + 1 < len(batches) else checkpoint(epoch + 1, 0)
            if stop:
                break
        if stop:
            break
        epoch, start_batch = epoch + 1, 0
        if val is not None and run.is_main:
            metrics = _validate(moco, val, cfg, run, step, epoch)
            if cfg.data.select_by and (score := _selection_score(metrics, cfg.data.select_by)) > best["score"]:
                best = {"epoch": epoch, "score": score}
                save_encoder(moco.encoder_q, run.dir / "best", preprocess)
        checkpoint(epoch, 0)  # after the check, so a resumed run knows the best epoch so far
    bar.close()
    out = {}
    if run.is_main and not stop:
        if cfg.data.select_by:
            out = {**save_encoder(moco.encoder_q, run.dir / "last", preprocess), "selected_epoch": best["epoch"],
                   "selected_score": best["score"], "select_by": cfg.data.select_by}

            for name in ("encoder.safetensors", "encoder.yaml", "preprocess.yaml"):  # the selected epoch is the run's encoder
                write_bytes_atomic(run.dir / name, (run.dir / "best" / name).read_bytes())
            out["encoder"] = str(run.dir / "encoder.safetensors")
        else:
            out = save_encoder(moco.encoder_q, run.dir, preprocess)
    if run.world_size > 1:
        torch.distributed.barrier()
    return {"steps": step, "epochs": epoch, "last": last, "run_dir": str(run.dir),
            "sigma_act": cfg.moco.sigma_act, "sigma_act_source": sigma_source,
            "holdout_episodes": len(set(np.asarray(rows.groups)[held])), **out}


def _selection_score(metrics: dict[str, float], select_by: str) -> float:
    return float(np.mean([metrics[k] for k in SELECT_BY[select_by]]))


def _step(model, moco, opt, sched, cfg: Config, data, cached, idx, gen, device) -> dict[str, float]:
    """One optimizer step on batch ``idx`` of ``data`` = (rows, images, previous-row index or None)
    (augmented views, or cached patch features as both views)."""
    rows, images, prev = data
    use_dec = cfg.model.decision_dim > 0
    if cached is None:
        (xq, eq, sq, dq), (xk, ek, sk, dk), brake = _batch(images, rows, prev, idx, cfg, gen, device)
        q, keys = model((xq, eq), (xk, ek), sk, brake, k_decision=dk if use_dec else None)
    else:  # frozen backbone: the same (unaugmented) patch features feed both encoders
        p = cached[torch.as_tensor(idx)].to(device)
        eq = temporal_ego(rows.ego, idx, prev, cfg.model.frames).to(device)
        sq = torch.as_tensor(rows.steer[idx]).to(device)
        brake = torch.as_tensor(rows.brake_on[idx]).to(device)
        dq = _decisions(rows, idx)
        dq = None if dq is None else dq.to(device)
        q, keys = model((p, eq), (p, eq), sq, brake, method="from_patches", k_decision=dq if use_dec else None)
    loss, stats = labelled_contrastive_loss(q, sq, brake, keys, cfg.moco, head_dim=cfg.model.head_dim,
                                            q_decision=dq if use_dec else None)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    sched.step()
    return stats
