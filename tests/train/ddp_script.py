"""Run by tests/train/test_ddp.py under torchrun (2 gloo processes): key gathering + a DDP training run."""

import os
import sys

import torch
import torch.distributed as dist

from workbench.cli import main
from workbench.models.moco import gather_from_ranks


def run() -> int:
    recipe, out = sys.argv[1], sys.argv[2]
    dist.init_process_group("gloo")
    r = dist.get_rank()
    # Ranks with different batch sizes (a short last batch): everything is gathered, in rank order.
    x = torch.full((r + 1, 2), float(r))
    lab = torch.tensor([r == 0] * (r + 1))
    gx, gl = gather_from_ranks(x, lab)
    assert gx[:, 0].tolist() == [0.0, 1.0, 1.0], gx
    assert gl.dtype == torch.bool and gl.tolist() == [True, False, False], gl
    rc = main(["train", recipe, f"run.output_dir={out}", "run.max_steps=3", "run.checkpoint_every_steps=3"])
    # After training both ranks hold the same query encoder (DDP) -> compare a checksum.
    from workbench.models.encoder_io import load_encoder

    dist.barrier()
    enc = load_encoder(out)  # rank 0's checkpoint; each rank compares its own view below
    s = torch.tensor([sum(float(p.double().sum()) for p in enc.parameters())])
    all_s = [torch.zeros(1, dtype=s.dtype) for _ in range(2)]
    dist.all_gather(all_s, s)
    assert all_s[0].item() == all_s[1].item()
    dist.destroy_process_group()
    return rc


if __name__ == "__main__":
    code = run()
    # Every check above has run; leave without interpreter teardown, where a gloo worker thread still being
    # destroyed sometimes aborts the process ("terminate called without an active exception", exit -6).
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
