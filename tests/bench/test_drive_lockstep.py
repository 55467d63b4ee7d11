"""``workbench bench drive --lockstep N``: one-by-one against side-by-side episodes, measured in one run."""

import json

from workbench.cli import main


def test_bench_lockstep_reports_both_and_agrees(tiny_bundle_parts, tmp_path):
    bundle, _ = tiny_bundle_parts
    before = sorted(p.relative_to(bundle) for p in bundle.rglob("*"))
    out = tmp_path / "lockstep.json"
    assert main(["bench", "drive", "--bundle", str(bundle), "--lockstep", "4", "--steps", "3", "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["episodes"] == 4 and r["one_by_one"]["decisions"] == r["lockstep"]["decisions"] > 4
    assert r["same_decisions"] == r["compared_decisions"] == r["one_by_one"]["decisions"]
    assert r["same_episode_lengths"] is True
    ratio = r["lockstep"]["decisions_per_s"] / r["one_by_one"]["decisions_per_s"]
    assert abs(r["speedup"] - ratio) < 0.01 and r["speedup"] > 0
    # a benchmark writes nothing into the bundle it measures (no memory log, no lock file)
    assert sorted(p.relative_to(bundle) for p in bundle.rglob("*")) == before
