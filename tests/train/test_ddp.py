"""Two CPU processes (torchrun, gloo): keys gathered across ranks before they join the loss and the queue."""

import copy
import os
import subprocess
import sys
from pathlib import Path

import torch
import yaml

from workbench.testing.tiny_contrastive import TINY_RECIPE, make_tiny_contrastive

HERE = Path(__file__).resolve().parent


def test_two_process_gloo_training_gathers_keys(tmp_path):
    data = make_tiny_contrastive(tmp_path / "con")
    recipe = copy.deepcopy(TINY_RECIPE)
    recipe["data"]["dataset"] = str(data)
    recipe["optim"]["batch_size"] = 4
    (tmp_path / "r.yaml").write_text(yaml.safe_dump(recipe))
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(HERE.parents[1])}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           str(HERE / "ddp_script.py"), str(tmp_path / "r.yaml"), str(out)],
                          capture_output=True, text=True, timeout=240, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ck = torch.load(out / "checkpoints" / "step-00000003.pt", weights_only=False)
    # 3 steps x 4 keys per rank x 2 ranks: the queue holds the keys of both ranks
    assert int(ck["moco"]["queue_valid"].sum()) == 24
