"""LeapAD memory-bank import/export on the format sample (tests/fixtures/leapad_memory_format, see PROVENANCE.md)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from workbench.agent.memory import Experience
from workbench.builders.memory.leapad import (
    NOTICES,
    export_leapad,
    import_leapad,
    leapad_objects,
    leapad_user_text,
    parse_leapad_user,
)
from workbench.errors import LogError

FIX = Path(__file__).resolve().parents[2] / "fixtures" / "leapad_memory_format"
JSON, NPY = FIX / "memory_sample.json", FIX / "memory_sample.npy"


@pytest.fixture(scope="module")
def imported():
    return import_leapad(JSON, NPY)


def test_import_counts_actions_and_ego_state(imported):
    exps, tokens = imported
    raw = json.loads(JSON.read_text())
    assert len(exps) == 6 and tokens.shape == (6, 1536) and tokens.dtype == np.float32
    assert [e.decision for e in exps] == ["STOP", "AC", "DC", "DC", "STOP", "IDLE"]
    assert [e.extras["leapad"]["speed_mps"] for e in exps] == [6.41, 3.2, 7.95, 5.02, 4.4, 2.1]
    assert [e.extras["steer"] for e in exps] == [0.01, 0.0, -0.02, 0.0, 0.0, 0.35]
    assert [e.ego_state[8] for e in exps] == [6.41, 3.2, 7.95, 5.02, 4.4, 2.1]
    npy = np.load(NPY)
    for i, (e, rec) in enumerate(zip(exps, raw)):
        e.validate()
        assert e.origin == "import" and e.token_index == i and e.id == f"leapad-memory_sample-{i:06d}"
        assert e.description + e.ego_text == rec["messages"][0]["content"]
        assert e.ego_text.startswith("## Ego state\n Your current speed is")
        assert e.answer_text() == rec["messages"][1]["content"]
        np.testing.assert_array_equal(tokens[e.token_index], npy[i])
    assert exps[0].reasoning.startswith("A vehicle is 12m ahead in the ego lane")


def test_import_objects_lights_and_notices(imported):
    exps, _ = imported
    sedan = exps[0].extras["leapad"]["objects"]
    assert len(sedan) == 1
    assert sedan[0]["ref"] == "a white sedan is 12m ahead in the ego lane, moving in the same direction"
    assert sedan[0]["box"] == [0.452, 0.481, 0.561, 0.602] and sedan[0]["view"] == "front"
    assert (sedan[0]["category"], sedan[0]["distance_m"], sedan[0]["lane_relation"]) == ("car", 12.0, "ego_lane")
    assert exps[1].extras["leapad"]["objects"] == []
    ped = exps[3].extras["leapad"]["objects"][0]
    assert (ped["category"], ped["distance_m"], ped["lane_relation"]) == ("pedestrian", 18.0, "crossing")
    light = exps[4].extras["leapad"]["objects"]
    assert [(o["category"], o["light"], o["view"], o["distance_m"]) for o in light] == \
           [("traffic_light", "red", "far-sighted", 30.0)]
    assert [e.extras["leapad"]["notices"] for e in exps] == [[], [], [], [], ["cross"], ["turn"]]
    # navigation command inferred from the notices: cross -> STRAIGHT, turn with steer > 0 -> RIGHT
    assert exps[4].ego_state[:6] == [0, 0, 1, 0, 0, 0] and exps[5].ego_state[:6] == [0, 1, 0, 0, 0, 0]
    assert exps[0].ego_state[:6] == [0, 0, 0, 1, 0, 0]
    objs = leapad_objects(exps[4])
    assert objs[0].category == "traffic_light" and objs[0].attributes == ["traffic_light.red"]
    assert objs[0].distance == 30.0


def test_round_trip_is_byte_exact(imported, tmp_path):
    exps, tokens = imported
    # through the bank's own serialisation (bank.jsonl) and back
    exps = [Experience.from_dict(json.loads(json.dumps(e.to_dict()))) for e in exps]
    n = export_leapad(exps, tokens, tmp_path / "m.json", tmp_path / "m.npy")
    assert n == 6
    assert (tmp_path / "m.json").read_bytes() == JSON.read_bytes()
    assert (tmp_path / "m.npy").read_bytes() == NPY.read_bytes()
    again, tok2 = import_leapad(tmp_path)  # a folder with one .json; the sibling .npy is found
    assert [e.to_dict() for e in again] == [dict(e.to_dict(), id=e.id.replace("memory_sample", "m"),
                                                 teacher=dict(e.teacher, file="m.json"),
                                                 extras={**e.extras, "leapad": {**e.extras["leapad"],
                                                                                "file": "m.json"}})
                                            for e in exps]
    np.testing.assert_array_equal(tok2, tokens)
    with pytest.raises(LogError, match="exists"):
        export_leapad(exps, tokens, tmp_path / "m.json", tmp_path / "m.npy")


def test_export_of_our_own_experiences(tmp_path):
    tokens = np.arange(12, dtype=np.float32).reshape(3, 4)
    left = [1.0, 0, 0, 0, 0, 0, 4.0, 0.0, 4.0]  # LEFT command, 4 m/s
    ours = [
        Experience(id="a", source_ref=None, description="A car is 9 m ahead in my lane, stopped.",
                   ego_text="Your current speed is 4.0 m/s, acceleration 0.0 m/s², navigation: turn left.",
                   reasoning="The car ahead is stopped and close.", decision="STOP", ego_state=left, token_index=2,
                   extras={"steer": -0.25}),
        Experience(id="b", source_ref=None, description="x", ego_text="y", reasoning="", decision=None,
                   token_index=0),  # failed teacher: skipped
        Experience(id="c", source_ref=None, description="", ego_text="", reasoning="Clear road.", decision="AC",
                   ego_state=[0, 0, 0, 1, 0, 0, 2.345, 0, 2.345], token_index=1),
    ]
    assert export_leapad(ours, tokens, tmp_path / "o.json", tmp_path / "o.npy") == 2
    recs = json.loads((tmp_path / "o.json").read_text())
    np.testing.assert_array_equal(np.load(tmp_path / "o.npy"), tokens[[2, 1]])
    user = recs[0]["messages"][0]["content"]
    assert user == ("## Scene Description\n The important object information from the front view: \n"
                    "A car is 9 m ahead in my lane, stopped.\n"
                    "The traffic light information from the far-sighted view: \n"
                    "No need to refer to the information in the far-sighted view.\n"
                    "## Ego state\n Your current speed is 4.0 m/s. Your current steering value is -0.25.\n"
                    + NOTICES["turn"])
    assert recs[0]["messages"][1] == {"role": "assistant",
                                      "content": "## Reasoning\nThe car ahead is stopped and close.\n## Decision\nSTOP"}
    assert "There are no important objects in the scene." in recs[1]["messages"][0]["content"]
    back, _ = import_leapad(tmp_path / "o.json", tmp_path / "o.npy")
    assert [(e.decision, e.extras["leapad"]["speed_mps"], e.extras["steer"]) for e in back] == \
           [("STOP", 4.0, -0.25), ("AC", 2.35, 0.0)]
    assert back[0].extras["leapad"]["notices"] == ["turn"] and back[0].ego_state[0] == 1.0
    assert leapad_user_text(back[0]) == user


def _write(tmp_path: Path, records, rows: int | None = None) -> tuple[Path, Path]:
    j, n = tmp_path / "bad.json", tmp_path / "bad.npy"
    j.write_text(json.dumps(records))
    np.save(n, np.zeros((len(records) if rows is None else rows, 8), np.float32))
    return j, n


def _sample() -> list[dict]:
    return json.loads(JSON.read_text())


@pytest.mark.parametrize("mutate, field, message", [
    (lambda r: r[2]["messages"][0].update(role="system"), "messages[0].role", "expected role 'user'"),
    (lambda r: r[2]["messages"].reverse(), "messages[0].role", "expected role 'user'"),
    (lambda r: r[2]["messages"].pop(), "messages", "user, assistant"),
    (lambda r: r[2]["messages"][1].update(content="## Reasoning\nHmm."), "messages[1].content",
     "no '## Decision'"),
    (lambda r: r[2]["messages"][1].update(content="## Reasoning\nHmm.\n## Decision\nJUMP"), "messages[1].content",
     "'JUMP' is not one of"),
    (lambda r: r[2]["messages"][0].update(content="Hello"), "messages[0].content", "does not start with"),
    (lambda r: r[2]["messages"][0].update(content=r[2]["messages"][0]["content"].replace(" m/s.", " km/h.")),
     "messages[0].content", "ego state"),
])
def test_malformed_records_name_file_record_field(tmp_path, mutate, field, message):
    recs = _sample()
    mutate(recs)
    j, n = _write(tmp_path, recs)
    with pytest.raises(LogError, match=message) as ei:
        import_leapad(j, n)
    assert (ei.value.file, ei.value.record, ei.value.field) == (str(j), 2, field)


def test_row_count_mismatch_and_bad_files(tmp_path):
    j, n = _write(tmp_path, _sample(), rows=5)
    with pytest.raises(LogError, match="5 embedding rows but 6 records") as ei:
        import_leapad(j, n)
    assert (ei.value.file, ei.value.field) == (str(n), "rows")
    j.write_text('{"messages": []}')
    with pytest.raises(LogError, match="list of records"):
        import_leapad(j, n)
    with pytest.raises(LogError, match="no such file"):
        import_leapad(tmp_path / "missing.json")
    # texts only when there is no .npy beside the .json
    d = tmp_path / "textonly"
    d.mkdir()
    shutil.copy(JSON, d / "mem.json")
    exps, tokens = import_leapad(d / "mem.json")
    assert tokens is None and len(exps) == 6 and all(e.token_index is None for e in exps)


def test_unknown_notice_is_kept_verbatim():
    text = json.loads(JSON.read_text())[1]["messages"][0]["content"] + "## Notice\n Something new.\n"
    scene = parse_leapad_user(text)
    assert scene["notices"] == ["## Notice\n Something new.\n"]
