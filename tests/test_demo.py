"""The demo pipeline end to end (what `make demo` runs), small: every stage must succeed and write its output."""

import json
from pathlib import Path

from workbench.demo import run_demo, stages


def test_demo_pipeline_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert run_demo(out, episodes=4, workers=1) == 0
    summary = json.loads((out / "demo_summary.json").read_text())
    assert [s["rc"] for s in summary["stages"]] == [0] * len(stages(out, episodes=4, workers=1))
    for marker in [s.done_marker for s in stages(out, episodes=4, workers=1) if s.done_marker]:
        assert Path(marker).exists(), marker
    sim = json.loads((out / "sim" / "stats.json").read_text())
    assert sum(v["episodes"] for v in sim.values() if isinstance(v, dict) and "episodes" in v) == 4
    mem = json.loads((out / "memory" / "stats.json").read_text())
    assert mem["records"] > 0 and mem["fewshot"]["k"] == 3
    row = json.loads((out / "instruct_drivelm_qa" / "train.jsonl").read_text().splitlines()[0])
    assert row["mode"] == "drivelm_qa"  # asked for explicitly: the library default is multi_view
    mv = json.loads((out / "instruct_drivelm_multiview" / "train.jsonl").read_text().splitlines()[0])
    assert mv["mode"] == "multi_view" and len(mv["images"]) == 6
    assert "Elaboration:" in mv["messages"][-1]["content"] and " m/s" in mv["messages"][-1]["content"]
    # A second run keeps finished stages instead of redoing them.
    capsys.readouterr()
    assert run_demo(out, episodes=4, workers=1) == 0
    assert "(already done:" in capsys.readouterr().out
