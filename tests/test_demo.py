"""The demo pipeline end to end (what `make demo` runs), small: every stage must succeed and write its output."""

import json
from dataclasses import replace
from pathlib import Path

from workbench.demo import DEMO, DEMO_DRIVE_CONFIGS, REFERENCE_BUNDLE, run_demo, stages


def test_demo_pipeline_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    size = replace(DEMO, reference_episodes=2, reference_steps=4)  # the reference drive cut to seconds
    assert run_demo(out, episodes=4, workers=1, size=size) == 0
    summary = json.loads((out / "demo_summary.json").read_text())
    assert [s["rc"] for s in summary["stages"]] == [0] * len(stages(out, episodes=4, workers=1, size=size))
    for marker in [s.done_marker for s in stages(out, episodes=4, workers=1, size=size) if s.done_marker]:
        assert Path(marker).exists(), marker
    sim = json.loads((out / "sim" / "stats.json").read_text())
    assert sim["all"]["episodes"] == sum(v["episodes"] for k, v in sim.items() if k != "all") == 4
    mem = json.loads((out / "memory" / "stats.json").read_text())
    assert mem["records"] > 0 and mem["fewshot"]["k"] == 3
    assert mem["fewshot"]["layout"] == "terse"  # the layout the CPU recipe is trained on
    bank = [json.loads(line) for line in (out / "memory" / "bank.jsonl").read_text().splitlines()]
    assert sum(e["reasoning"].startswith("Lanes: ") for e in bank) > len(bank) / 2  # the CPU recipe's stepwise R
    # --policy mix collects accidents, so the demo builds reflection examples from them.
    # (policies cycle per round of the four scenarios: these 4 episodes are expert ones, the default 8 mix both)
    assert sum(sim["all"]["policy"].values()) == 4 and sim["all"]["crashed_frames"] > 0
    assert "--policy" in stages(out, episodes=4, workers=1)[0].argv and "mix" in stages(out, episodes=4, workers=1)[0].argv
    assert mem["reflection"]["prompts"] > 0 and mem["reflection"]["queued_frames"] > 0
    prompts = (out / "memory" / "reflection" / "prompts.jsonl").read_text().splitlines()
    assert len(prompts) == mem["reflection"]["prompts"] and all(json.loads(p)["queue"] for p in prompts)
    row = json.loads((out / "instruct_drivelm_qa" / "train.jsonl").read_text().splitlines()[0])
    assert row["mode"] == "drivelm_qa"  # asked for explicitly: the library default is multi_view
    mv = json.loads((out / "instruct_drivelm_multiview" / "train.jsonl").read_text().splitlines()[0])
    assert mv["mode"] == "multi_view" and len(mv["images"]) == 6
    assert "Elaboration:" in mv["messages"][-1]["content"] and " m/s" in mv["messages"][-1]["content"]
    drive = json.loads((out / "drive" / "results.json").read_text())
    assert set(drive["configs"]) == set(DEMO_DRIVE_CONFIGS.split(","))
    assert all(c["episodes"] == 2 for c in drive["configs"].values())
    assert (out / "export" / "bundle" / "manifest.json").exists() and (out / "drive" / "continual_learning.png").exists()
    # The shipped reference bundle drives: its trained fast LLM answers every decision (no fallback), with memories,
    # and the reflection round re-drives the seeds; the bundle itself is only read.
    ref = json.loads((out / "drive_reference" / "results.json").read_text())
    fast = ref["configs"]["fast_tokens_reflect"]
    assert fast["episodes"] == 2 and fast["fallback_rate"] == 0.0 and ref["configs"]["teacher"]["episodes"] == 2
    assert [r["round"] for r in ref["rounds"]] == [0, 1]
    assert not (REFERENCE_BUNDLE / "memory" / "appended.jsonl").exists()
    # A second run keeps finished stages instead of redoing them.
    capsys.readouterr()
    assert run_demo(out, episodes=4, workers=1, size=size) == 0
    assert "(already done:" in capsys.readouterr().out


def test_full_flag_parses_to_the_recipes_as_written(tmp_path, capsys):
    """--full (make demo DEMO_ARGS=--full) is parsed and planned only, never run here (it takes an hour or more)."""
    import shutil
    import subprocess

    from workbench.demo import DEMO, FULL, main
    from workbench.runner.config import DEFAULT_CONFIGS

    out = tmp_path / "full"
    assert main(["--full", "--dry-run", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert not out.exists()  # a dry run writes nothing
    full, demo = stages(out, episodes=FULL.episodes, workers=2, size=FULL), stages(out, episodes=8, workers=2)
    assert printed.count("$ workbench ") == len(full) == len(demo)
    by: dict = {}  # the first stage of each command (the reference bundle's drive comes after the demo's)
    for st in full:
        by.setdefault(st.argv[0] + (" " + st.argv[1] if st.argv[0] in ("train", "eval", "export") else ""), st.argv)
    enc = next(s.argv for s in full if "scene_encoder_cpu.yaml" in " ".join(s.argv))
    llm = next(s.argv for s in full if "fast_llm_cpu.yaml" in " ".join(s.argv))
    assert not any(a.startswith(("optim.", "run.max_steps")) for a in enc + llm)  # the recipes as written
    assert "optim.epochs=2" in next(s.argv for s in demo if "scene_encoder_cpu.yaml" in " ".join(s.argv))
    assert not any(a.startswith("max_examples") for a in by["eval llm"])
    col, drive = full[0].argv, by["drive"]
    assert col[col.index("--episodes") + 1] == "32" and "--episodes 32 " in printed
    assert drive[drive.index("--episodes") + 1] == "20" and drive[drive.index("--steps") + 1] == "30"
    assert drive[drive.index("--configs") + 1].split(",") == DEFAULT_CONFIGS  # every default configuration
    assert DEMO.episodes == 8 and str(out / "drive") in printed
    assert main(["--full", "--dry-run", "--episodes", "12"]) == 0
    printed = capsys.readouterr().out
    assert "--episodes 12 " in printed and "demo_out/full/sim" in printed  # its own folder, apart from demo_out
    if shutil.which("make"):  # the Makefile hands DEMO_ARGS to the demo
        make = subprocess.run(["make", "-n", "demo", "DEMO_ARGS=--full --dry-run"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parents[1])
        assert "-m workbench.demo --full --dry-run" in make.stdout
