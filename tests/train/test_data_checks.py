"""Training and evaluation read a contrastive set only when its files match the manifest's sha256 (an edited
image is refused, naming the file), unless check_hashes=false."""

from __future__ import annotations

import copy

import pytest

from workbench.errors import LogError
from workbench.evaluate.retrieval import RetrievalEvalConfig, evaluate_retrieval
from workbench.testing.tiny_contrastive import TINY_RECIPE, make_tiny_contrastive
from workbench.train.harness import train


def test_an_edited_image_is_refused_unless_hashes_are_skipped(tmp_path):
    data = make_tiny_contrastive(tmp_path / "con", {"train": 3, "val": 1})
    image = sorted(data.glob("images/*/*.png"))[0]
    image.write_bytes(image.read_bytes()[:-1] + b"\0")  # the same size: only the sha256 tells
    recipe = copy.deepcopy(TINY_RECIPE)
    recipe["data"]["dataset"] = str(data)
    recipe["run"]["output_dir"] = str(tmp_path / "enc")
    recipe["optim"]["epochs"] = 1
    with pytest.raises(LogError, match="changed since the build"):
        train(recipe)
    recipe["data"]["check_hashes"] = False
    recipe["run"]["output_dir"] = str(tmp_path / "enc2")
    assert train(recipe)["steps"] > 0
    with pytest.raises(LogError, match="changed since the build"):
        evaluate_retrieval(RetrievalEvalConfig(bank=f"{data}:train", queries=f"{data}:val", out=str(tmp_path / "e"),
                                               baselines=["random"], tsne=False))
