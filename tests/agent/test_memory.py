"""The experience record and the memory bank on disk (no builder involved)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from workbench.agent.memory import (
    BANK_FILE,
    STATS_FILE,
    Experience,
    MemoryBank,
    SourceRef,
    experience_dict,
    load_experiences,
)
from workbench.agent.prompts import PROMPT_VERSION
from workbench.errors import ConfigError, LogError


def _bank(n: int = 4) -> MemoryBank:
    exps = [Experience(f"x/{i}", SourceRef("sim", f"ep{i % 2}", i, i * 100_000), f"D{i}", f"E{i}", f"R{i}",
                       ("AC", "DC", "STOP", "IDLE")[i % 4], split="train" if i < 3 else "val",
                       ego_state=[0.0] * 9, teacher={"name": "analytic"}, extras={"k": [i]}) for i in range(n)]
    return MemoryBank(exps)


def test_save_load_round_trip_records_prompt_version(tmp_path):
    bank = _bank()
    bank.save(tmp_path / "b")
    stats = json.loads((tmp_path / "b" / STATS_FILE).read_text())
    assert stats["prompt_version"] == PROMPT_VERSION and stats["records"] == 4 and stats["episodes"] == 2
    again = MemoryBank.load(tmp_path / "b")
    assert [e.to_dict() for e in again] == [e.to_dict() for e in bank]
    assert [e.id for e in load_experiences(tmp_path / "b" / BANK_FILE)] == [e.id for e in bank]
    assert [e.id for e in again.split("val")] == ["x/3"]
    assert experience_dict(bank[1]) == bank[1].to_dict()
    with pytest.raises(ConfigError, match="already exists"):
        bank.save(tmp_path / "b")


def test_tokens_and_hf_dataset(tmp_path):
    bank = _bank()
    tokens = np.arange(16, dtype=np.float32).reshape(4, 4)
    bank.attach_tokens(tokens[::-1], ids=[e.id for e in bank][::-1])
    assert [e.token_index for e in bank] == [3, 2, 1, 0]
    bank.save(tmp_path / "b")
    again = MemoryBank.load(tmp_path / "b")
    ds = again.to_hf_dataset()
    assert len(ds) == 4 and ds[0]["token"] == tokens[0].tolist() and ds[2]["decision"] == "STOP"
    assert json.loads(ds[1]["extras"]) == {"k": [1]} and ds[0]["source_ref"]["episode_id"] == "ep0"
    (tmp_path / "b" / "tokens.npy").write_bytes((tmp_path / "b" / "tokens.npy").read_bytes())  # still loads
    np.save(tmp_path / "b" / "tokens.npy", tokens[:2])  # rows missing for token_index 2, 3: named
    with pytest.raises(LogError, match="tokens.npy.*token_index"):
        MemoryBank.load(tmp_path / "b")
    with pytest.raises(ConfigError):
        bank.attach_tokens(tokens[:-1])


def test_answer_text_is_the_prompt_layout():
    e = Experience("a", None, "d", "e", "Because.", "DC")
    assert e.answer_text() == "## Reasoning\nBecause.\n## Decision\nDC"


def test_bad_records_are_rejected():
    good = Experience("a", None, "d", "e", "r", "IDLE").to_dict()
    with pytest.raises(LogError, match="unknown key"):
        Experience.from_dict({**good, "colour": "red"})
    with pytest.raises(LogError, match="outcome"):
        Experience.from_dict({**good, "outcome": "meh"})


def test_bad_bank_files_name_file_and_line(tmp_path):
    good = Experience("a", None, "d", "e", "r", "IDLE").to_dict()
    (tmp_path / "bank.jsonl").write_text(json.dumps(good) + "\n" + json.dumps({**good, "decision": "FLY"}) + "\n")
    with pytest.raises(LogError, match=r"bank.jsonl:line 2:decision"):
        MemoryBank.load(tmp_path)
    (tmp_path / "bank.jsonl").write_text("{not json\n")
    with pytest.raises(LogError, match="line 1"):
        MemoryBank.load(tmp_path)
    with pytest.raises(LogError, match="no memory bank"):
        MemoryBank.load(tmp_path / "nowhere")
    with pytest.raises(LogError, match="duplicate"):
        MemoryBank([Experience.from_dict(good), Experience.from_dict(good)]).save(tmp_path / "dup")
