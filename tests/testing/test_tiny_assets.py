"""The tiny test assets load back through the same entry points real checkpoints use."""

from __future__ import annotations

import torch


def test_tiny_causal_lm_reloads_and_trains(tiny_causal_lm_dir):
    from transformers import AutoModelForCausalLM, AutoTokenizer

    model = AutoModelForCausalLM.from_pretrained(tiny_causal_lm_dir)
    tok = AutoTokenizer.from_pretrained(tiny_causal_lm_dir)
    assert type(model).__name__ == "Qwen2ForCausalLM" and model.config.hidden_size == 64
    assert model.config.num_hidden_layers == 2 and (tiny_causal_lm_dir / "model.safetensors").exists()
    for t in ("<|im_start|>", "<|im_end|>", "<|endoftext|>"):
        assert len(tok(t, add_special_tokens=False)["input_ids"]) == 1, t
    assert tok.eos_token == "<|im_end|>" and tok.pad_token == "<|endoftext|>"
    msgs = [{"role": "user", "content": "What is ahead?"}, {"role": "assistant", "content": "A car 12 m ahead."}]
    text = tok.apply_chat_template(msgs, tokenize=False)
    assert text == ("<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n<|im_start|>user\nWhat is ahead?"
                    "<|im_end|>\n<|im_start|>assistant\nA car 12 m ahead.<|im_end|>\n")
    enc = tok.apply_chat_template(msgs, tokenize=True, return_dict=True, return_assistant_tokens_mask=True,
                                  return_tensors="pt")
    mask = enc.pop("assistant_masks").bool()
    answer = tok.decode(enc["input_ids"][0][mask[0]])
    assert answer == "A car 12 m ahead.<|im_end|>"  # the stop token is trained on
    labels = torch.where(mask, enc["input_ids"], torch.full_like(enc["input_ids"], -100))
    loss = model(**enc, labels=labels).loss
    assert torch.isfinite(loss) and loss.item() > 0
    loss.backward()
    assert model.model.embed_tokens.weight.grad is not None
    # <ref>/<box> are ordinary added tokens: kept by skip_special_tokens.
    assert tok.decode(tok("<ref>car</ref><|im_end|>")["input_ids"], skip_special_tokens=True) == "<ref>car</ref>"


def test_tiny_causal_lm_is_deterministic(tiny_causal_lm_dir, tmp_path):
    from safetensors.torch import load_file

    from workbench.testing.tiny_models import build_tiny_causal_lm

    build_tiny_causal_lm(tmp_path / "again")
    a, b = load_file(tiny_causal_lm_dir / "model.safetensors"), load_file(tmp_path / "again" / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert (tiny_causal_lm_dir / "tokenizer.json").read_text() == (tmp_path / "again" / "tokenizer.json").read_text()


def test_tiny_vit_features_survive_reload(tiny_vit_dir, tmp_path):
    from workbench.testing.tiny_vision import build_tiny_vit, load_tiny_vit

    model = load_tiny_vit(tiny_vit_dir)
    x = torch.rand(2, 3, 32, 32)
    feats = model(x)
    assert feats.shape == (2, 64) and torch.isfinite(feats).all()
    assert len(model.encoder.layers) == 2
    assert torch.equal(feats, build_tiny_vit(tmp_path / "vit_again")(x))  # same seed, same weights
    assert build_tiny_vit(tmp_path / "vit64", image_size=64)(torch.rand(1, 3, 64, 64)).shape == (1, 64)
