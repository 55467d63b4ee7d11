"""A NaN or an unknown category in a log stops a build with an error naming file, record and field, before
anything is written: it never reaches training data."""

from __future__ import annotations

import json
import shutil

import pytest

from workbench.builders.contrastive import ContrastiveConfig, build_contrastive
from workbench.builders.instruct import InstructConfig, build_instruct
from workbench.errors import LogError
from workbench.logs.spec import adhoc_spec
from workbench.testing.drive_logs import write_synthetic_logs


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    return write_synthetic_logs(tmp_path_factory.mktemp("bad") / "logs", 3, 8)


def _edited(clean, tmp_path, edit):
    logs = tmp_path / "logs"
    shutil.copytree(clean, logs)
    frames = sorted(logs.glob("*/frames.jsonl"))[0]
    rows = [json.loads(line) for line in frames.read_text().splitlines()]
    edit(rows)
    frames.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return adhoc_spec("native", str(logs)), frames, rows


@pytest.mark.parametrize("edit, field", [
    (lambda rows: rows[2]["ego"].update(speed=float("nan")), "ego.speed"),
    (lambda rows: rows[3]["objects"][0].update(category="spaceship"), "objects[0].category"),
])
@pytest.mark.parametrize("builder", ["contrastive", "instruct"])
def test_a_bad_value_stops_the_build(clean, tmp_path, edit, field, builder):
    spec, frames, rows = _edited(clean, tmp_path, edit)
    out = tmp_path / "out"
    with pytest.raises(LogError) as err:
        if builder == "contrastive":
            build_contrastive([spec], out, ContrastiveConfig(), progress=False)
        else:
            build_instruct(spec, out, InstructConfig(), progress=False)
    e = err.value
    assert e.file == str(frames) and e.field.startswith(field) and e.record.endswith(("/2", "/3"))
    assert not (out / "manifest.json").exists()
