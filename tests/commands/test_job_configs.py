"""Job configs round-trip: every output's config file is the job config, it loads back unchanged, and
``workbench build X --config OUT/config.yaml --out OUT2`` (``collect --config OUT/collect_config.yaml``)
reproduces the same bytes. The CLI and the Python API give the same result for the same arguments."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
import yaml

from workbench.cli import main
from workbench.config import load_config, save_config
from workbench.errors import ConfigError
from workbench.jobs import ContrastiveJob, InstructJob, MemoryJob
from workbench.testing.camera_logs import make_synthetic_log
from workbench.testing.drive_logs import write_synthetic_logs

#: stats.json keys (anywhere in the tree) that hold timings and so differ between two identical builds.
TIMING_KEYS = {"seconds", "records_per_s", "shards_s", "frames_per_s"}


def _hashes(root: Path, skip: set[str] = frozenset()) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name not in skip}


def _drop_timings(obj):
    if isinstance(obj, dict):
        return {k: _drop_timings(v) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, list):
        return [_drop_timings(v) for v in obj]
    return obj


def _assert_reproduced(out1: Path, out2: Path, timed: tuple[str, ...] = (), timings_only: tuple[str, ...] = ()) -> None:
    """Same files, same bytes; ``timed`` files (stats.json) equal once their timing keys are dropped;
    ``timings_only`` files (timings.json) hold nothing but wall-clock figures and are only required to exist."""
    h1, h2 = _hashes(out1, set(timed) | set(timings_only)), _hashes(out2, set(timed) | set(timings_only))
    for name in timings_only:
        assert sorted(p.relative_to(out1) for p in out1.rglob(name)) == sorted(
            p.relative_to(out2) for p in out2.rglob(name))
    assert h1.keys() == h2.keys()
    assert [k for k in h1 if h1[k] != h2[k]] == []
    for name in timed:
        for p1 in out1.rglob(name):
            p2 = out2 / p1.relative_to(out1)
            assert _drop_timings(json.loads(p1.read_text())) == _drop_timings(json.loads(p2.read_text()))


def _assert_loads_back(cls, path: Path, tmp_path: Path) -> None:
    """The saved job config loads back as ``cls`` and saves to the very same bytes."""
    job = load_config(cls, path)
    again = save_config(job, tmp_path / "again.yaml")
    assert again.read_text() == path.read_text()
    assert load_config(cls, again) == job


@pytest.fixture(scope="module")
def camera_log(tmp_path_factory) -> Path:
    return make_synthetic_log(tmp_path_factory.mktemp("cam") / "log", n_episodes=3, n_frames=6, width=160,
                              height=90)


@pytest.fixture(scope="module")
def drive_log(tmp_path_factory) -> Path:
    return write_synthetic_logs(tmp_path_factory.mktemp("drive") / "log", 6, 24, crash_every=3)


def test_instruct_round_trip(camera_log, tmp_path):
    # The same folder name in another place: dataset cards are titled by their folder name.
    out1, out2 = tmp_path / "a" / "out", tmp_path / "b" / "out"
    assert main(["build", "instruct", "--source", "native", "--input", str(camera_log), "--out", str(out1),
                 "box_format=internvl", "image_size=56", "split.val_fraction=0.5", "--workers", "1"]) == 0
    saved = yaml.safe_load((out1 / "config.yaml").read_text())
    assert list(saved) == ["instruct", "spec"]
    assert saved["instruct"]["box_format"] == "internvl" and saved["spec"]["split"]["val_fraction"] == 0.5
    _assert_loads_back(InstructJob, out1 / "config.yaml", tmp_path)
    assert main(["build", "instruct", "--config", str(out1 / "config.yaml"), "--out", str(out2)]) == 0
    _assert_reproduced(out1, out2)
    # Flags and overrides win over the file; instruct.KEY and a bare KEY are the same setting.
    out3 = tmp_path / "c"
    assert main(["build", "instruct", "--config", str(out1 / "config.yaml"), "--out", str(out3),
                 "instruct.box_format=qwen-vl"]) == 0
    assert yaml.safe_load((out3 / "config.yaml").read_text())["instruct"]["box_format"] == "qwen-vl"


def test_contrastive_round_trip(camera_log, tmp_path):
    # The same folder name in another place: dataset cards are titled by their folder name.
    out1, out2 = tmp_path / "a" / "out", tmp_path / "b" / "out"
    assert main(["build", "contrastive", "--source", "native", "--input", str(camera_log), "--out", str(out1),
                 "stride=2", "split.val_fraction=0.5"]) == 0
    saved = yaml.safe_load((out1 / "config.yaml").read_text())
    assert list(saved) == ["contrastive", "specs"] and saved["contrastive"]["stride"] == 2
    _assert_loads_back(ContrastiveJob, out1 / "config.yaml", tmp_path)
    assert main(["build", "contrastive", "--config", str(out1 / "config.yaml"), "--out", str(out2)]) == 0
    _assert_reproduced(out1, out2)


def test_memory_round_trip(drive_log, tmp_path):
    # The same folder name in another place: dataset cards are titled by their folder name.
    out1, out2 = tmp_path / "a" / "out", tmp_path / "b" / "out"
    assert main(["build", "memory", "--source", "native", "--input", str(drive_log), "--out", str(out1),
                 "--fewshot", "--reflection", "fewshot.key=ego", "analytic.safe_headway_s=2.5", "stride=2"]) == 0
    saved = yaml.safe_load((out1 / "config.yaml").read_text())
    assert list(saved) == ["memory", "specs"] and saved["memory"]["analytic"]["safe_headway_s"] == 2.5
    _assert_loads_back(MemoryJob, out1 / "config.yaml", tmp_path)
    assert main(["build", "memory", "--config", str(out1 / "config.yaml"), "--out", str(out2)]) == 0
    # The build's timings live apart in timings.json, so stats.json is byte-identical.
    _assert_reproduced(out1, out2, timings_only=("timings.json",))
    assert (out2 / "sft" / "train.jsonl").exists() and (out2 / "reflection").is_dir()


def test_collect_round_trip(tmp_path):
    from workbench.sim.recorder import CollectConfig

    # The same folder name in another place: dataset cards are titled by their folder name.
    out1, out2 = tmp_path / "a" / "out", tmp_path / "b" / "out"
    assert main(["collect", "--scenario", "highway,merge", "--episodes", "2", "--seed", "5", "--steps", "3",
                 "--image-size", "96x64", "--out", str(out1), "--no-progress", "sim.vehicles=3"]) == 0
    _assert_loads_back(CollectConfig, out1 / "collect_config.yaml", tmp_path)
    assert load_config(CollectConfig, out1 / "collect_config.yaml").sim.vehicles == 3
    assert main(["collect", "--config", str(out1 / "collect_config.yaml"), "--out", str(out2), "--no-progress"]) == 0
    _assert_reproduced(out1, out2, timed=("stats.json",))


@pytest.mark.parametrize("argv, key", [
    (["build", "memory", "--out", "{tmp}/m", "teacher=llm", "llm.base_ur=http://x"], "base_ur"),
    (["build", "memory", "--out", "{tmp}/m", "analytic.safe_headway=2"], "safe_headway"),
    (["build", "memory", "--out", "{tmp}/m", "fewshot.key=txt"], "txt"),
    (["build", "instruct", "--out", "{tmp}/i", "mode=multiview"], "multiview"),
    (["collect", "--out", "{tmp}/c", "sim.pixels_per_meter=4"], "pixels_per_meter"),
    (["collect", "--out", "{tmp}/c", "sim.scenario=merge"], "sim.scenario"),
])
def test_typos_in_sub_configs_fail_before_work(argv, key, drive_log, tmp_path, capsys):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    if argv[0] == "build":
        argv[2:2] = ["--source", "native", "--input", str(drive_log)]
    assert main(argv) == 2
    assert key in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing was written


def test_literal_fields_are_checked_by_the_loader():
    from workbench.builders.instruct import InstructConfig
    from workbench.config import check

    with pytest.raises(ConfigError, match=r"mode: 'qa' is not one of \['multi_view', 'multi_frame', 'drivelm_qa'\]"):
        load_config(InstructConfig, {"mode": "qa"})
    with pytest.raises(ConfigError, match="resize_mode"):
        check(InstructConfig(resize_mode="crop"))  # a config built in Python gets the same check
    assert load_config(InstructConfig, {"box_format": "internvl"}).box_format == "internvl"


def test_cli_and_python_api_default_to_the_same_mode(tmp_path):
    """DriveLM input: multi_view on the CLI and in Python alike (drivelm_qa only when asked for)."""
    from workbench.builders.instruct import InstructConfig, build_instruct
    from workbench.logs.spec import load_spec

    spec_path = Path(__file__).resolve().parents[2] / "datasets" / "drivelm-sample.yaml"
    assert main(["build", "instruct", "--spec", str(spec_path), "--out", str(tmp_path / "cli"), "image_size=56"]) == 0
    build_instruct(load_spec(spec_path), tmp_path / "api", InstructConfig(image_size=56), progress=False)
    cli_rows = (tmp_path / "cli" / "train.jsonl").read_text()
    assert json.loads(cli_rows.splitlines()[0])["mode"] == "multi_view"
    assert cli_rows == (tmp_path / "api" / "train.jsonl").read_text()
