"""Training without the padding mask on right-padded batches: the same loss and gradients as with it, the hook
fires only in training mode on right-padded batches, and the CPU recipe's loss curve is unchanged by it."""

from __future__ import annotations

import pytest
import torch
from transformers import Qwen2Config, Qwen2ForCausalLM

from tests.train.test_llm import RECIPES, TINY_SCRATCH
from workbench.cli import main
from workbench.testing.tiny_sft import make_tiny_sft
from workbench.train.harness import read_metrics
from workbench.train.padding import drop_right_padding_mask, is_right_padded


@pytest.fixture(scope="module")
def sft(tmp_path_factory):
    return make_tiny_sft(tmp_path_factory.mktemp("mem"), k=1)


def _cpu_recipe_log(sft, out, *extra: str) -> list[dict]:
    """The metrics rows with a loss of the CPU recipe (tiny sizes) on 16 examples, batch 4, 2 epochs: 8 steps."""
    assert main(["train", str(RECIPES / "fast_llm_cpu.yaml"), f"data.dataset={sft}", f"run.output_dir={out}",
                 *TINY_SCRATCH, "data.max_examples=16", "optim.global_batch_size=4", "optim.epochs=2",
                 "run.log_every_steps=1", "run.checkpoint_every_steps=0", "run.progress=false",
                 "run.tensorboard=false", *extra]) == 0
    return [m for m in read_metrics(out) if "loss" in m]


def test_is_right_padded():
    assert is_right_padded(torch.tensor([[1, 1, 1], [1, 1, 0], [1, 0, 0]]))
    assert not is_right_padded(torch.tensor([[1, 1, 1], [0, 1, 1]]))  # left padding
    assert not is_right_padded(torch.tensor([[1, 0, 1]]))  # a hole


def _tiny_batch():
    torch.manual_seed(0)
    cfg = Qwen2Config(vocab_size=97, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                      num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=64)
    model = Qwen2ForCausalLM(cfg)
    lengths = torch.tensor([20, 13, 7, 16])
    ids = torch.randint(1, 97, (4, 20))
    mask = (torch.arange(20)[None] < lengths[:, None]).long()
    ids = ids.masked_fill(mask == 0, 0)  # pad id 0
    labels = ids.masked_fill(mask == 0, -100)
    labels[:, :3] = -100  # a prompt: outside the loss
    return model, ids, mask, labels


def _loss_and_grads(model, ids, mask, labels):
    model.zero_grad()
    loss = model(input_ids=ids, attention_mask=mask, labels=labels).loss
    loss.backward()
    return loss.item(), [p.grad.clone() for p in model.parameters()]


def test_right_padded_batch_trains_the_same_without_its_mask():
    model, ids, mask, labels = _tiny_batch()
    model.train()
    with_mask, grads = _loss_and_grads(model, ids, mask, labels)
    seen = []
    spy = model.register_forward_pre_hook(lambda m, a, kw: seen.append(kw.get("attention_mask")), with_kwargs=True)
    handle = drop_right_padding_mask(model)
    # the spy was registered first, so it sees the mask; a second spy after the hook sees what the model gets
    after = []
    spy2 = model.register_forward_pre_hook(lambda m, a, kw: after.append(kw.get("attention_mask")), with_kwargs=True)
    without, grads_without = _loss_and_grads(model, ids, mask, labels)
    assert seen[-1] is mask and after[-1] is None
    assert without == pytest.approx(with_mask, abs=1e-5)
    for g, h in zip(grads, grads_without, strict=True):
        torch.testing.assert_close(h, g, atol=1e-5, rtol=1e-4)
    # without the mask the pads would matter if the batch were not right-padded: a left-padded one keeps it
    left = mask.flip(1)
    model(input_ids=ids.flip(1), attention_mask=left, labels=labels.flip(1))
    assert after[-1] is left
    model.eval()  # evaluation and generation keep the mask
    with torch.no_grad():
        model(input_ids=ids, attention_mask=mask)
    assert after[-1] is mask
    for h in (handle, spy, spy2):
        h.remove()


def test_dropping_the_mask_on_left_padding_would_change_the_loss():
    # the guard matters: a left-padded batch's loss differs without its mask
    model, ids, mask, labels = _tiny_batch()
    ids, mask, labels = ids.flip(1), mask.flip(1), labels.flip(1)
    with_mask = float(model(input_ids=ids, attention_mask=mask, labels=labels).loss)
    without = float(model(input_ids=ids, labels=labels).loss)
    assert abs(with_mask - without) > 1e-3


def test_cpu_recipe_loss_curve_is_the_same_without_the_mask(sft, tmp_path):
    curves = {drop: [m["loss"] for m in _cpu_recipe_log(sft, tmp_path / drop, "optim.per_device_batch_size=4",
                                                         f"train.drop_padding_mask={drop}")]
              for drop in ("false", "true")}
    assert len(curves["true"]) == 8
    assert curves["true"] == pytest.approx(curves["false"], abs=1e-4)
    assert curves["true"][0] != pytest.approx(curves["true"][-1], abs=1e-2)  # it trained


@pytest.mark.parametrize("drop", [False, True])
def test_recipe_hooks_the_model_the_trainer_calls(drop, sft, tmp_path):
    from workbench.train import padding
    from workbench.train.harness import Run, load_recipe_config
    from workbench.train.llm import build_trainer

    _, cfg = load_recipe_config(RECIPES / "fast_llm_cpu.yaml", [f"data.dataset={sft}", f"run.output_dir={tmp_path}/r",
                                                                *TINY_SCRATCH, f"train.drop_padding_mask={drop}"])
    trainer = build_trainer(cfg, Run.open(cfg))[0]
    hooks = list(trainer.model._forward_pre_hooks.values())
    assert (padding._drop_mask in hooks) is drop


def test_micro_batches_of_one_follow_the_same_loss_curve(sft, tmp_path):
    # optim.per_device_batch_size=1: no padding at all, the same examples per optimizer step (the same sampler
    # order), and the loss normalised over the whole step's answer tokens, so the same curve and gradient norms
    logs = {micro: [(m["loss"], m["grad_norm"]) for m in _cpu_recipe_log(
        sft, tmp_path / f"m{micro}", f"optim.per_device_batch_size={micro}")] for micro in (4, 1)}
    assert len(logs[1]) == 8
    assert [x for x, _ in logs[1]] == pytest.approx([x for x, _ in logs[4]], abs=1e-4)
    assert [g for _, g in logs[1]] == pytest.approx([g for _, g in logs[4]], rel=1e-3)


def test_lora_recipe_loss_curve_is_the_same_without_the_mask(sft, tmp_path):
    # with LoRA the trainer calls the PEFT wrapper; the hook sits on it and the curve is unchanged
    from tests.train.test_llm import LORA_RECIPES, ON_CPU
    from workbench.testing.tiny_sft import sft_texts
    from workbench.train.llm_scratch import save_family_tiny_lm

    model = save_family_tiny_lm(tmp_path / "model", sft_texts(sft), "qwen2.5")
    curves = {}
    for drop in ("false", "true"):
        out = tmp_path / drop
        assert main(["train", str(RECIPES / LORA_RECIPES["qwen2.5"]), f"model.path={model}", f"data.dataset={sft}",
                     f"run.output_dir={out}", *ON_CPU, "optim.lr=0.01", "data.max_examples=16",
                     "optim.global_batch_size=4", "optim.per_device_batch_size=4", "optim.epochs=1",
                     "run.log_every_steps=1", "run.checkpoint_every_steps=0", f"train.drop_padding_mask={drop}"]) == 0
        curves[drop] = [m["loss"] for m in read_metrics(out) if "loss" in m]
    assert len(curves["true"]) == 4
    assert curves["true"] == pytest.approx(curves["false"], abs=1e-4)
    assert curves["true"][0] != pytest.approx(curves["true"][-1], abs=1e-3)
