"""``workbench collect`` and ``workbench bench collect`` through the CLI, in-process."""

from __future__ import annotations

import json

from workbench.cli import main
from workbench.logs.native import NativeReader


def test_collect_command_writes_episodes_stats_and_config(tmp_path, capsys):
    out = tmp_path / "sim"
    args = ["collect", "--sim", "highway", "--scenario", "merge,roundabout", "--episodes", "2", "--seed", "3",
            "--out", str(out), "--steps", "3", "--image-size", "96x64", "--no-progress", "sim.vehicles=2"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "collected 2 episode(s)" in text and "merge: 1 episodes, 3 frames" in text
    stats = json.loads((out / "stats.json").read_text())
    assert sorted(stats) == ["all", "merge", "roundabout"]
    assert (out / "collect_config.yaml").read_text().count("vehicles: 2") == 1
    eps = list(NativeReader(out).iter_episodes())
    assert [e.episode_id for e in eps] == ["merge-3-00000", "roundabout-3-00001"]
    assert eps[0].frames[0].cameras["BEV"].width == 96
    # A re-run resumes: nothing to do.
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "collected 0 episode(s)" in text and "2 already finished" in text


def test_collect_rejects_bad_input(tmp_path, capsys):
    assert main(["collect", "--scenario", "moon", "--out", str(tmp_path / "x")]) == 2
    assert "moon" in capsys.readouterr().err
    assert main(["collect", "--out", str(tmp_path / "y"), "sim.not_a_field=1"]) == 2
    assert "not_a_field" in capsys.readouterr().err
    assert main(["collect", "--out", str(tmp_path / "z"), "--image-size", "big"]) == 2


def test_bench_collect_reports_shares(tmp_path, capsys):
    res_path = tmp_path / "bench.json"
    assert main(["bench", "collect", "--episodes", "1", "--steps", "3", "--image-size", "96x64", "--workers", "1",
                 "--repeats", "1", "--out", str(res_path)]) == 0
    res = json.loads(res_path.read_text())
    assert set(res["time_share"]) == {"simulate", "render", "observe", "write"}
    assert abs(sum(res["time_share"].values()) - 1.0) < 1e-3
    assert res["bare_loop_frames_per_s"] > 0 and res["recorder_frames_per_s_1_worker"] > 0
    assert res["recorder_thread_frames_per_s_1_worker"] > 0 and res["frames_per_mode"] == 3
    assert res["recorder_frames_per_s_per_worker_with_1"] > 0
