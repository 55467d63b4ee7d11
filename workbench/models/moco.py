"""MoCo with a labelled key queue, for the contrastive spaces of the scene encoder (ACT, ACC, optional DEC).

Like facebookresearch/moco's ``builder.py``: :class:`MoCo` takes the query encoder, keeps a momentum copy and
a FIFO queue of K keys in buffers, and returns what the loss needs; the loss stays outside
(:func:`labelled_contrastive_loss`). Differences, all deliberate:

* the queue stores each key's **steer and brake labels** and a **valid** flag: empty slots are masked out of
  the loss instead of carrying a sentinel label (ACO's -1 is a real steer value); with ``decisions=True`` also
  each key's **decision code** (``positives.decision_codes``; -1 = unknown, masked out of the DEC loss);
* any K and any batch size (the last, short batch too): enqueueing wraps around the ring;
* under ``torch.distributed`` the keys and labels of every rank are gathered (ranks may hold different batch
  sizes) before they join the loss and the queue, so all ranks keep the same queue; single-process runs need
  no process group.

The loss, per space (ACT: positive when |Δsteer| < σ_act; ACC: positive when brake states agree), as the
paper writes it: ``L = -log(Σ_P exp(g·z⁺/τ) / Σ_N exp(g·z⁻/τ))`` = LSE_N - LSE_P (log-sum-exp stable),
over the batch keys of every rank and the valid queue slots. A query with no positive or no negative key is
skipped and counted. ``loss="supcon"`` gives the supervised-contrastive form instead (mean over positives of
the log-softmax over all valid keys). The DEC space (the token's tail after the two heads, when the encoder
has ``decision_dim`` > 0) adds ``lambda_dec`` x the same loss with positives = same known decision; a query
with an unknown decision has no positive and adds nothing (zero gradient).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

from workbench.agent.positives import SIGMA_ACT, acc_positive_mask, act_positive_mask, dec_positive_mask
from workbench.errors import ConfigError

LOSSES = ("paper", "supcon")


@dataclass
class MoCoConfig:
    queue_size: int = 4096  # K keys (with labels) kept across batches
    momentum: float = 0.999  # θ_k <- m θ_k + (1 - m) θ_q
    temperature: float = 0.07
    # ACT positives' |Δsteer| bound for training (steer in [-1, 1]); None: the contrastive set's own sigma_act,
    # from its manifest (the label definition the set was built and described with)
    sigma_act: float | None = None
    loss: str = "paper"  # paper | supcon
    lambda_act: float = 1.0
    lambda_acc: float = 1.0
    lambda_dec: float = 1.0  # weight of the decision space (used only by an encoder with model.decision_dim > 0)

    def validate(self) -> None:
        if self.queue_size < 0:
            raise ConfigError(f"moco.queue_size must be >= 0, got {self.queue_size}")
        if not 0.0 <= self.momentum <= 1.0:
            raise ConfigError(f"moco.momentum must be in [0, 1], got {self.momentum}")
        if self.temperature <= 0 or (self.sigma_act is not None and self.sigma_act <= 0):
            raise ConfigError("moco.temperature and moco.sigma_act must be > 0")
        if self.loss not in LOSSES:
            raise ConfigError(f"moco.loss {self.loss!r} is not one of {LOSSES}")
        if min(self.lambda_act, self.lambda_acc, self.lambda_dec) < 0:
            raise ConfigError("moco.lambda_act, lambda_acc and lambda_dec must be >= 0")


@dataclass
class KeySet:
    """Keys the queries are contrasted with: this step's (gathered) batch keys, then the queue."""

    keys: torch.Tensor  # [N, D]
    steer: torch.Tensor  # [N] float
    brake: torch.Tensor  # [N] bool
    valid: torch.Tensor  # [N] bool (False: an empty queue slot)
    decision: torch.Tensor | None = None  # [N] int64 decision codes (-1: unknown); None without a DEC space


def _distributed() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


@torch.no_grad()
def gather_from_ranks(*tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Concatenate each tensor over ranks (rank order); ranks may hold different first dimensions."""
    if not _distributed():
        return tensors
    ws = dist.get_world_size()
    n = torch.tensor([tensors[0].shape[0]], device=tensors[0].device)
    sizes = [torch.zeros_like(n) for _ in range(ws)]
    dist.all_gather(sizes, n)
    sizes_i = [int(s.item()) for s in sizes]
    m = max(sizes_i)
    out = []
    for t in tensors:
        kind = t.dtype
        t = t.float() if kind == torch.bool else t  # gloo has no bool all_gather
        pad = torch.zeros((m, *t.shape[1:]), dtype=t.dtype, device=t.device)
        pad[: t.shape[0]] = t
        bufs = [torch.empty_like(pad) for _ in range(ws)]
        dist.all_gather(bufs, pad.contiguous())
        g = torch.cat([b[:s] for b, s in zip(bufs, sizes_i)])
        out.append(g.bool() if kind == torch.bool else g)
    return tuple(out)


class MoCo(nn.Module):
    """Query encoder + momentum key encoder + labelled FIFO queue (buffers, so they are checkpointed)."""

    def __init__(self, encoder: nn.Module, dim: int, queue_size: int = 4096, momentum: float = 0.999,
                 decisions: bool = False):
        super().__init__()
        self.encoder_q = encoder
        self.encoder_k = copy.deepcopy(encoder)
        for p in self.encoder_k.parameters():
            p.requires_grad_(False)
        self.momentum = momentum
        self.queue_size = queue_size
        self.register_buffer("queue", torch.zeros(queue_size, dim))
        self.register_buffer("queue_steer", torch.zeros(queue_size))
        self.register_buffer("queue_brake", torch.zeros(queue_size, dtype=torch.bool))
        self.register_buffer("queue_valid", torch.zeros(queue_size, dtype=torch.bool))
        self.register_buffer("queue_ptr", torch.zeros((), dtype=torch.long))
        self.decisions = decisions
        if decisions:  # only then, so a two-space run's checkpoints keep their keys
            self.register_buffer("queue_decision", torch.full((queue_size,), -1, dtype=torch.long))

    @torch.no_grad()
    def momentum_update(self) -> None:
        """θ_k <- m θ_k + (1 - m) θ_q in two multi-tensor ops (one kernel launch per op, not per parameter)."""
        pk = list(self.encoder_k.parameters())
        pq = [p.detach() for p in self.encoder_q.parameters()]
        torch._foreach_mul_(pk, self.momentum)
        torch._foreach_add_(pk, pq, alpha=1.0 - self.momentum)
        bq, bk = list(self.encoder_q.buffers()), list(self.encoder_k.buffers())
        if bk:
            torch._foreach_copy_(bk, bq)  # BatchNorm statistics follow the query encoder

    @torch.no_grad()
    def enqueue(self, keys: torch.Tensor, steer: torch.Tensor, brake: torch.Tensor,
                decision: torch.Tensor | None = None) -> None:
        """FIFO insert of ``len(keys)`` keys at the pointer, wrapping around; more than K keeps the last K.
        ``decision``: the keys' decision codes (a queue made with ``decisions=True`` needs them)."""
        k = self.queue_size
        if k == 0:
            return
        if self.decisions and decision is None:
            raise ValueError("this queue stores decision codes: enqueue(..., decision=codes)")
        keys, steer, brake = keys[-k:], steer[-k:], brake[-k:]
        idx = (self.queue_ptr + torch.arange(len(keys), device=keys.device)) % k
        self.queue[idx] = keys.detach().to(self.queue.dtype)
        self.queue_steer[idx] = steer.to(self.queue_steer.dtype)
        self.queue_brake[idx] = brake.bool()
        if self.decisions:
            self.queue_decision[idx] = decision[-k:].long()
        self.queue_valid[idx] = True
        self.queue_ptr.copy_((self.queue_ptr + len(keys)) % k)

    def forward(self, q_inputs: tuple, k_inputs: tuple, k_steer: torch.Tensor, k_brake: torch.Tensor,
                method: str = "forward", k_decision: torch.Tensor | None = None) -> tuple[torch.Tensor, KeySet]:
        """Queries [B, D] (with grad) and the key set: the gathered batch keys of this step, then a snapshot of
        the queue from before this step's enqueue. ``method`` names the encoder function the inputs go to
        (``from_patches`` for cached backbone features); ``k_decision``: the keys' decision codes (needed
        with ``decisions=True``)."""
        if self.decisions and k_decision is None:
            raise ValueError("this MoCo keeps decision codes: pass k_decision")
        q = getattr(self.encoder_q, method)(*q_inputs)
        with torch.no_grad():
            self.momentum_update()
            k = getattr(self.encoder_k, method)(*k_inputs)
            labels = (k_steer.float(), k_brake.bool()) + ((k_decision.long(),) if self.decisions else ())
            k, ks, kb, *kd = gather_from_ranks(k, *labels)
        keyset = KeySet(
            keys=torch.cat([k, self.queue.clone()]), steer=torch.cat([ks, self.queue_steer.clone()]),
            brake=torch.cat([kb, self.queue_brake.clone()]),
            valid=torch.cat([torch.ones(len(k), dtype=torch.bool, device=k.device), self.queue_valid.clone()]),
            decision=torch.cat([kd[0], self.queue_decision.clone()]) if self.decisions else None)
        # after the snapshot, so autograd never sees an in-place change
        self.enqueue(k, ks, kb, kd[0] if self.decisions else None)
        return q, keyset


def space_loss(logits: torch.Tensor, pos: torch.Tensor, neg: torch.Tensor, kind: str = "paper"
               ) -> tuple[torch.Tensor, int]:
    """Mean loss over usable queries of one space and the number of skipped queries.

    ``logits`` [Q, N] = g·z/τ; ``pos``/``neg`` [Q, N] bool (invalid keys in neither). ``paper``: LSE over
    negatives minus LSE over positives; ``supcon``: -mean over positives of the log-softmax over P ∪ N.
    """
    used = pos.any(1) & neg.any(1) if kind == "paper" else pos.any(1)
    skipped = int((~used).sum())
    if not used.any():
        return logits.sum() * 0.0, skipped
    lg, p, n = logits[used], pos[used], neg[used]
    ninf = torch.finfo(lg.dtype).min
    lse_p = torch.logsumexp(lg.masked_fill(~p, ninf), dim=1)
    if kind == "paper":
        lse_n = torch.logsumexp(lg.masked_fill(~n, ninf), dim=1)
        return (lse_n - lse_p).mean(), skipped
    log_prob = lg - torch.logsumexp(lg.masked_fill(~(p | n), ninf), dim=1, keepdim=True)
    return (-(log_prob * p).sum(1) / p.sum(1)).mean(), skipped


def labelled_contrastive_loss(q: torch.Tensor, q_steer: torch.Tensor, q_brake: torch.Tensor, keyset: KeySet,
                              cfg: MoCoConfig, *, head_dim: int | None = None,
                              q_decision: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """L = λ_act L_act + λ_acc L_acc (+ λ_dec L_dec) over the spaces of the tokens; also returns logging stats.

    ``head_dim``: width of the ACT and ACC heads (None: half the token, a two-space token). A token longer than
    2 x head_dim has a DEC space (its tail), which needs ``q_decision`` and ``keyset.decision``."""
    h = q.shape[1] // 2 if head_dim is None else head_dim
    valid = keyset.valid[None, :]
    act_pos = act_positive_mask(q_steer.float(), keyset.steer.float(),
                                cfg.sigma_act if cfg.sigma_act is not None else SIGMA_ACT)
    acc_pos = acc_positive_mask(q_brake.bool(), keyset.brake.bool())
    spaces = [("act", slice(0, h), act_pos, ~act_pos, cfg.lambda_act),
              ("acc", slice(h, 2 * h), acc_pos, ~acc_pos, cfg.lambda_acc)]
    if q.shape[1] > 2 * h:
        if q_decision is None or keyset.decision is None:
            raise ValueError("a token with a decision head needs q_decision and keyset.decision")
        dec_pos, dec_neg = dec_positive_mask(q_decision.long(), keyset.decision.long())
        spaces.append(("dec", slice(2 * h, q.shape[1]), dec_pos, dec_neg, cfg.lambda_dec))
    stats: dict[str, float] = {"queries": float(len(q)), "keys": float(keyset.valid.sum())}
    total = q.new_zeros(())
    for name, sl, pos, neg, lam in spaces:
        logits = q[:, sl] @ keyset.keys[:, sl].to(q.dtype).T / cfg.temperature
        loss, skipped = space_loss(logits, pos & valid, neg & valid, cfg.loss)
        total = total + lam * loss
        stats[f"loss_{name}"] = float(loss.detach())
        stats[f"skipped_{name}"] = float(skipped)
        stats[f"pos_frac_{name}"] = float(((pos & valid).sum() / valid.sum().clamp(min=1) / len(q)).detach())
    stats["loss"] = float(total.detach())
    return total, stats
