"""The tiny Qwen2-VL and InternVL models reload through from_pretrained with their family's special tokens."""

from __future__ import annotations

import pytest


@pytest.mark.parametrize("family", ["qwen2-vl", "internvl"])
def test_tiny_vlm_reloads_with_the_familys_tokens(family, tmp_path):
    from transformers import AutoProcessor, AutoTokenizer

    from workbench.testing.tiny_vlm import build_tiny_vlm
    from workbench.train import vlm_data

    out = build_tiny_vlm(family, tmp_path / family)
    fam = vlm_data.family(family)
    model = vlm_data.model_class(fam).from_pretrained(out)
    proc = AutoProcessor.from_pretrained(out)
    tok = AutoTokenizer.from_pretrained(out)
    assert model.config.model_type in fam.model_types and (out / "model.safetensors").exists()
    assert type(proc).__name__ == ("Qwen2VLProcessor" if family == "qwen2-vl" else "InternVLProcessor")
    family_tokens = (["<|vision_start|>", "<|image_pad|>", "<|vision_end|>"] if family == "qwen2-vl" else
                     ["<img>", "<IMG_CONTEXT>", "</img>"])
    for t in ["<|im_start|>", "<|im_end|>", *family_tokens]:
        assert len(tok(t, add_special_tokens=False)["input_ids"]) == 1, t
    if family == "internvl":  # the processor reads InternVL's named tokens off the tokenizer
        assert (tok.start_image_token, tok.context_image_token, tok.end_image_token) == ("<img>", "<IMG_CONTEXT>", "</img>")
        assert proc.image_token_id == tok.convert_tokens_to_ids("<IMG_CONTEXT>") == model.config.image_token_id
        assert model.config.image_seq_length == proc.image_seq_length == 4  # (56/14)^2 / 4
    else:
        assert model.config.image_token_id == tok.convert_tokens_to_ids("<|image_pad|>")
    ids = tok("<ref>car</ref><box>[[1, 2, 3, 4]]</box><|im_end|>", add_special_tokens=False)["input_ids"]
    assert tok.decode(ids, skip_special_tokens=True) == "<ref>car</ref><box>[[1, 2, 3, 4]]</box>"
    assert tok.eos_token == "<|im_end|>" and model.config.get_text_config().eos_token_id == tok.eos_token_id
