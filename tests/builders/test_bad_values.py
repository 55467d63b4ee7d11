"""A NaN or an unknown category in a log stops a build with an error naming file, record and field, before
anything is written: it never reaches training data. The logs have cameras, so the clean log builds with every
builder and only the bad value can stop it."""

from __future__ import annotations

import json
import shutil

import pytest

from workbench.agent.memory_config import MemoryConfig
from workbench.builders.contrastive import ContrastiveConfig, build_contrastive
from workbench.builders.instruct import InstructConfig, build_instruct
from workbench.builders.memory.bank import build_memory
from workbench.errors import LogError
from workbench.logs.spec import adhoc_spec
from workbench.testing.camera_logs import make_synthetic_log

EDITS = {"ego.speed": lambda rows: rows[2]["ego"].update(speed=float("nan")),
         "objects[0].category": lambda rows: rows[3]["objects"][0].update(category="spaceship")}


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    return make_synthetic_log(tmp_path_factory.mktemp("bad") / "logs", 3, 8, width=64, height=48)


def _build(builder, spec, out):
    if builder == "contrastive":
        return build_contrastive([spec], out, ContrastiveConfig(), progress=False)
    if builder == "instruct":
        return build_instruct(spec, out, InstructConfig(), progress=False)
    return build_memory(spec, out, MemoryConfig())


@pytest.mark.parametrize("field", list(EDITS))
@pytest.mark.parametrize("builder", ["contrastive", "instruct", "memory"])
def test_a_bad_value_stops_the_build(clean, tmp_path, field, builder):
    _build(builder, adhoc_spec("native", str(clean)), tmp_path / "ok")  # the clean log builds
    logs = tmp_path / "logs"
    shutil.copytree(clean, logs)
    frames = sorted(logs.glob("*/frames.jsonl"))[0]
    rows = [json.loads(line) for line in frames.read_text().splitlines()]
    EDITS[field](rows)
    frames.write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "out"
    with pytest.raises(LogError) as err:
        _build(builder, adhoc_spec("native", str(logs)), out)
    # names file, record and field (the memory builder's shard runner wraps it as a bad record)
    assert str(frames) in str(err.value) and f"/{2 if field == 'ego.speed' else 3}:{field}" in str(err.value)
    assert not (out / "manifest.json").exists()
