"""The answer-only token loss: with every weight 1 it is TRL's own loss, a digit weight w scales exactly the digits'
share, and the CPU recipe's loss curve is the same with the head on the answer positions only."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from workbench.testing.tiny_sft import make_tiny_sft, sft_texts
from workbench.train.harness import Run, load_recipe_config
from workbench.train.llm_scratch import save_family_tiny_lm

REPO = Path(__file__).resolve().parents[2]
ON_CPU = ["train.bf16=false", "train.gradient_checkpointing=false", "model.dtype=float32", "run.device=cpu",
          "run.progress=false", "run.tensorboard=false", "run.threads=1", "data.max_examples=4",
          "optim.per_device_batch_size=4", "optim.global_batch_size=4", "lora.enabled=false"]


@pytest.fixture(scope="module")
def setup(tmp_path_factory) -> tuple[Path, Path]:
    sft = make_tiny_sft(tmp_path_factory.mktemp("mem"), k=1)
    return sft, save_family_tiny_lm(tmp_path_factory.mktemp("model") / "m", sft_texts(sft), "qwen2.5")


def _trainer_and_batch(setup, tmp_path: Path, weight: float, *extra: str):
    from workbench.train.llm import build_trainer

    sft, model_dir = setup
    _, cfg = load_recipe_config(REPO / "recipes" / "fast_llm_qwen25_0p5b_lora.yaml", [
        f"model.path={model_dir}", f"data.dataset={sft}", f"run.output_dir={tmp_path / str(weight)}", *ON_CPU,
        f"train.digit_loss_weight={weight}", "data.train_on_prompt=true", *extra])  # the tiny answers have no digits
    trainer, _, _ = build_trainer(cfg, Run.open(cfg))
    batch = next(iter(trainer.get_train_dataloader()))
    return trainer, batch


def test_digit_weights_mark_the_digit_tokens_only(setup):
    from transformers import AutoTokenizer

    from workbench.train.token_loss import digit_token_weights

    tok = AutoTokenizer.from_pretrained(setup[1])
    w = digit_token_weights(tok, 0.25)
    ids = tok("speed 21.8 m/s", add_special_tokens=False)["input_ids"]
    pieces = [tok.decode([i]) for i in ids]
    assert [float(w[i]) for i in ids] == [0.25 if p.strip().isdigit() else 1.0 for p in pieces]
    assert sum(p.strip().isdigit() for p in pieces) == 3  # Qwen's split: one token per digit


def test_weight_one_is_trls_loss_and_a_digit_weight_scales_the_digits_only(setup, tmp_path):
    plain, batch = _trainer_and_batch(setup, tmp_path, 1.0)
    assert type(plain).__name__ == "SFTTrainer"
    model = plain.model.eval()
    with torch.no_grad():
        trl_loss = float(plain.compute_loss(model, dict(batch)))
        answer_only, _ = _trainer_and_batch(setup, tmp_path / "a", 1.0, "train.answer_logits_only=true")
        assert type(answer_only).__name__ == "AnswerLossSFTTrainer" and answer_only.token_weights is None
        ours_one = float(answer_only.compute_loss(model, dict(batch)))
        half, _ = _trainer_and_batch(setup, tmp_path, 0.5)
        assert type(half).__name__ == "AnswerLossSFTTrainer"
        w_half = half.token_weights
        ours_half = float(half.compute_loss(model, dict(batch)))
        # the same sums by hand: digits' and words' shares of the label tokens' nll
        logits = model(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"]).logits[:, :-1]
        target = batch["labels"][:, 1:]
        mask = target != -100
        nll = torch.nn.functional.cross_entropy(logits.transpose(1, 2), target.clamp(min=0), reduction="none")
        digit = (w_half[target.clamp(min=0)] == 0.5) & mask
    n = int(mask.sum())
    assert int(digit.sum()) > 0
    assert ours_one == pytest.approx(trl_loss, rel=1e-5)
    assert ours_one == pytest.approx(float(nll[mask].sum()) / n, rel=1e-5)
    assert ours_half == pytest.approx((float(nll[mask & ~digit].sum()) + 0.5 * float(nll[digit].sum())) / n, rel=1e-5)
    assert ours_half < ours_one


def test_cpu_recipe_loss_curve_is_the_same_with_the_head_on_the_answer_only(tmp_path):
    from tests.train.test_padding import _cpu_recipe_log

    sft = make_tiny_sft(tmp_path / "mem", k=1)
    logs = {only: [(m["loss"], m["grad_norm"], m["mean_token_accuracy"]) for m in _cpu_recipe_log(
        sft, tmp_path / only, "optim.per_device_batch_size=2", f"train.answer_logits_only={only}")]
        for only in ("false", "true")}
    assert len(logs["true"]) == 8
    for i in range(3):  # loss, gradient norm, TRL's token accuracy metric
        assert [row[i] for row in logs["true"]] == pytest.approx([row[i] for row in logs["false"]], rel=1e-3, abs=1e-4)
    assert logs["true"][0][0] != pytest.approx(logs["true"][-1][0], abs=1e-2)  # it trained
