import json

import numpy as np
import pytest
import yaml

from workbench.builders.contrastive import (
    ContrastiveConfig,
    build_contrastive,
    load_contrastive,
    pick_cameras,
)
from workbench.config import load_config
from workbench.errors import ConfigError
from workbench.logs.native import write_episode
from workbench.logs.schema import Camera, Controls, Frame
from workbench.logs.spec import adhoc_spec
from workbench.testing.drive_logs import synthetic_episode

IMG = np.zeros((8, 8, 3), np.uint8)


def write_logs(root, n=6, frames=20, cams=("CAM_FRONT", "CAM_BACK"), brake_all=None, seed=0):
    for e in range(n):
        ep = synthetic_episode(f"ep{e:03d}", frames, seed=seed, lane_change=e % 2 == 1)
        images = {}
        for f in ep.frames:
            f.cameras = {c: Camera(c, "x.png", 8, 8) for c in cams}
            images[f.index] = {c: IMG for c in cams}
            if brake_all is not None:
                f.controls.brake_on = brake_all
        write_episode(ep, root, images=images)
    return root


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    return write_logs(tmp_path_factory.mktemp("clogs"))


def test_records_splits_and_files(logs, tmp_path):
    spec = adhoc_spec("native", str(logs), overrides=["split.val_fraction=0.5"])
    stats = build_contrastive([spec], tmp_path / "c", ContrastiveConfig(stride=2))
    out = tmp_path / "c"
    assert {p.name for p in out.iterdir()} >= {"stats.json", "config.yaml", "README.md", "manifest.json"}
    train, val = load_contrastive(out, "train"), load_contrastive(out, "val")
    assert len(train) + len(val) == 6 * 10  # 20 frames, stride 2
    assert stats["splits"]["train"]["records"] == len(train)
    # Split by episode: no episode on both sides, and it matches the spec.
    tr_eps, va_eps = set(train["episode_id"]), set(val["episode_id"])
    assert tr_eps and va_eps and not tr_eps & va_eps
    assert all(spec.split_of(e) == "val" for e in va_eps)
    row = train[0]
    # images=copy (default): re-encoded into the folder at 224x224 JPEG, resolved to absolute paths on load.
    assert row["cameras"] == ["CAM_FRONT"]
    assert row["images"] == [str(out.resolve() / "images" / logs.name / row["episode_id"] / "CAM_FRONT" /
                                 f"{row['frame_index']:06d}.jpg")]
    import cv2
    assert cv2.imread(row["images"][0]).shape == (224, 224, 3)
    assert len(row["ego_state"]) == 9 and -1.0 <= row["steer"] <= 1.0
    assert row["frame_index"] % 2 == 0 and row["id"] == f"{row['dataset']}/{row['episode_id']}/{row['frame_index']}"
    assert np.mean(train["weight"]) == pytest.approx(1.0, rel=1e-5)
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["contrastive"]["stride"] == 2
    on_disk = json.loads((out / "stats.json").read_text())
    s = on_disk["splits"]["train"]
    assert sum(s["steer_histogram"]["counts"]) == len(train)
    assert s["brake_on"]["true"] + s["brake_on"]["false"] == len(train)
    assert 0.0 < s["positive_fraction"]["act"] <= 1.0 and 0.0 < s["positive_fraction"]["acc"] <= 1.0


def test_positive_fraction_matches_the_rule(logs, tmp_path):
    from workbench.agent.positives import act_positive_mask, positive_fraction

    spec = adhoc_spec("native", str(logs), overrides=["split.val_fraction=0.0"])
    stats = build_contrastive([spec], tmp_path / "c", ContrastiveConfig(format="jsonl"))
    ds = load_contrastive(tmp_path / "c", "train")
    expect = positive_fraction(act_positive_mask(np.array(ds["steer"], np.float32)))
    pf = stats["splits"]["train"]["positive_fraction"]
    assert pf["act"] == pytest.approx(expect, abs=1e-5)
    assert pf["act_by_sigma"]["0.04"] == pf["act"] and pf["act_by_sigma"]["0.02"] <= pf["act"] <= pf["act_by_sigma"]["0.08"]


def test_degenerate_brake_space_warns(tmp_path):
    logs = write_logs(tmp_path / "l", n=2, frames=10, cams=("CAM_FRONT",), brake_all=False)
    stats = build_contrastive([adhoc_spec("native", str(logs))], tmp_path / "c", ContrastiveConfig())
    assert any("ACC space is degenerate" in w for w in stats["warnings"])
    assert "degenerate" in (tmp_path / "c" / "README.md").read_text()


def test_camera_choice_and_skips(tmp_path):
    logs = write_logs(tmp_path / "l", n=2, frames=6, cams=("CAM_BACK",))
    with pytest.raises(ConfigError, match="no usable frame"):
        build_contrastive([adhoc_spec("native", str(logs))], tmp_path / "c", ContrastiveConfig())
    stats = build_contrastive([adhoc_spec("native", str(logs))], tmp_path / "c",
                              ContrastiveConfig(cameras=["CAM_BACK"], stride=3))
    assert sum(s["records"] for s in stats["splits"].values()) == 4
    f = Frame("e", 0, 0, cameras={"rgb_front_left": Camera("rgb_front_left", "a", 1, 1),
                                  "rgb_front": Camera("rgb_front", "b", 1, 1)})
    assert pick_cameras(f, None) == ["rgb_front"]
    assert pick_cameras(Frame("e", 0, 0, cameras={"top": Camera("top", "a", 1, 1)}), None) == ["top"]
    assert pick_cameras(Frame("e", 0, 0), ["CAM_FRONT"]) is None


def test_frames_without_controls_are_counted(tmp_path):
    ep = synthetic_episode("nc", 5)
    for f in ep.frames[:2]:
        f.controls = None
    write_episode(ep, tmp_path / "l")
    stats = build_contrastive([adhoc_spec("native", str(tmp_path / "l"))], tmp_path / "c",
                              ContrastiveConfig(require_images=False))
    assert stats["skipped_frames"] == {"no_controls": 2}


def test_balancing_upweights_rare_bins(tmp_path):
    ep = synthetic_episode("bal", 40)
    for i, f in enumerate(ep.frames):
        f.controls = Controls(steer=0.5 if i < 4 else 0.0, brake_on=False)
    write_episode(ep, tmp_path / "l")
    spec = adhoc_spec("native", str(tmp_path / "l"), overrides=["split.val_fraction=0.0"])
    build_contrastive([spec], tmp_path / "c", ContrastiveConfig(require_images=False, format="jsonl"))
    ds = load_contrastive(tmp_path / "c")
    w = np.array(ds["weight"])
    rare = np.array(ds["steer"]) > 0.4
    assert w[rare].sum() == pytest.approx(w[~rare].sum(), rel=1e-5)  # fully balanced: equal mass per bin
    build_contrastive([spec], tmp_path / "c2", ContrastiveConfig(require_images=False, balance=False))
    assert set(load_contrastive(tmp_path / "c2")["weight"]) == {1.0}


def test_mixing_datasets_with_weights(tmp_path):
    a = write_logs(tmp_path / "a", n=3, frames=10, cams=("CAM_FRONT",))
    b = write_logs(tmp_path / "b", n=1, frames=10, cams=("CAM_FRONT",), seed=1)
    sa = adhoc_spec("native", str(a), overrides=["name=carla", "split.val_fraction=0.0"])
    sb = adhoc_spec("native", str(b), overrides=["name=nusc", "split.val_fraction=0.0"])
    cfg = load_config(ContrastiveConfig, {}, ["dataset_weights.carla=1", "dataset_weights.nusc=1", "balance=false"])
    stats = build_contrastive([sa, sb], tmp_path / "c", cfg)
    ds = load_contrastive(tmp_path / "c")
    w, names = np.array(ds["weight"]), np.array(ds["dataset"])
    assert stats["splits"]["train"]["datasets"] == {"carla": 30, "nusc": 10}
    assert w[names == "carla"].sum() == pytest.approx(w[names == "nusc"].sum(), rel=1e-5)
    with pytest.raises(ConfigError, match="unique"):
        build_contrastive([sa, sa], tmp_path / "d", cfg)


def test_never_overwrites_a_finished_set(logs, tmp_path):
    spec = adhoc_spec("native", str(logs))
    build_contrastive([spec], tmp_path / "c", ContrastiveConfig(stride=5))
    with pytest.raises(ConfigError, match="overwrite"):
        build_contrastive([spec], tmp_path / "c", ContrastiveConfig(stride=5))
    build_contrastive([spec], tmp_path / "c", ContrastiveConfig(stride=10, overwrite=True))
    assert yaml.safe_load((tmp_path / "c" / "config.yaml").read_text())["contrastive"]["stride"] == 10
    assert not (tmp_path / ".c.partial").exists()
    with pytest.raises(ConfigError, match="sigma_act"):
        load_config(ContrastiveConfig, {}, ["sigma_act=0"])


def test_cli(logs, tmp_path):
    from workbench.cli import main

    rc = main(["build", "contrastive", "--source", "native", "--input", str(logs), "--out", str(tmp_path / "c"),
               "stride=4", "split.val_fraction=0.5"])
    assert rc == 0 and (tmp_path / "c" / "stats.json").exists()
    assert main(["build", "contrastive", "--source", "native", "--input", str(logs), "--out", str(tmp_path / "c")]) == 2
    assert main(["build", "contrastive", "--source", "native", "--input", str(logs), "--out", str(tmp_path / "d"),
                 "no_such_option=1"]) == 2


def test_cli_cameras(logs, tmp_path):
    from workbench.cli import main

    assert main(["build", "contrastive", "--source", "native", "--input", str(logs), "--out", str(tmp_path / "c"),
                 "--cameras", "CAM_BACK,CAM_FRONT", "stride=10", "format=jsonl"]) == 0
    row = load_contrastive(tmp_path / "c", "train")[0]
    assert row["cameras"] == ["CAM_BACK", "CAM_FRONT"] and len(row["images"]) == 2


def test_mixing_weights_are_shares_and_names_are_checked(tmp_path):
    a = write_logs(tmp_path / "a", n=3, frames=10, cams=("CAM_FRONT",))
    b = write_logs(tmp_path / "b", n=1, frames=10, cams=("CAM_FRONT",), seed=1)
    sa = adhoc_spec("native", str(a), overrides=["name=carla", "split.val_fraction=0.0"])
    sb = adhoc_spec("native", str(b), overrides=["name=nusc", "split.val_fraction=0.0"])
    # Naming one dataset only: the other gets weight 1 (a share), not its record count.
    cfg = load_config(ContrastiveConfig, {}, ["dataset_weights.nusc=3", "balance=false"])
    build_contrastive([sa, sb], tmp_path / "c", cfg)
    ds = load_contrastive(tmp_path / "c")
    w, names = np.array(ds["weight"]), np.array(ds["dataset"])
    assert w[names == "nusc"].sum() / w.sum() == pytest.approx(0.75, rel=1e-5)
    assert np.mean(w) == pytest.approx(1.0, rel=1e-5)
    # No weights: mass proportional to size (all weights 1 without balancing).
    build_contrastive([sa, sb], tmp_path / "c2", ContrastiveConfig(balance=False))
    assert set(load_contrastive(tmp_path / "c2")["weight"]) == {1.0}
    bad = load_config(ContrastiveConfig, {}, ["dataset_weights.nuscenes=1"])
    with pytest.raises(ConfigError, match=r"unknown dataset\(s\) \['nuscenes'\]"):
        build_contrastive([sa, sb], tmp_path / "c3", bad)
    assert not (tmp_path / "c3").exists()


def test_chance_level_stats_and_warning(tmp_path):
    # Episodes a, b steer 0.0, episode c steers 0.5; nobody brakes (all in train).
    for name, steer in (("a", 0.0), ("b", 0.0), ("c", 0.5)):
        ep = synthetic_episode(name, 4)
        for f in ep.frames:
            f.controls = Controls(steer=steer, brake_on=False)
        write_episode(ep, tmp_path / "l")
    spec = adhoc_spec("native", str(tmp_path / "l"), overrides=["split.val_fraction=0.0"])
    stats = build_contrastive([spec], tmp_path / "c", ContrastiveConfig(require_images=False))
    ch = json.loads((tmp_path / "c" / "stats.json").read_text())["splits"]["train"]["chance_p_at_1"]
    # a's and b's queries: 4 positives among the 8 frames of the other two episodes; c's: none of a's and b's.
    assert ch["act"] == pytest.approx((8 * 0.5 + 4 * 0.0) / 12, abs=1e-6) and ch["acc"] == 1.0
    assert stats["warnings"] == ["train: ACC space is degenerate: chance-level P@1 1.000 > 0.7 (random retrieval "
                                 "scores that); brake_on true 0, false 12"]
    assert "ACT chance P@1" in (tmp_path / "c" / "README.md").read_text()
    stats = build_contrastive([spec], tmp_path / "c2", ContrastiveConfig(require_images=False, chance_warn_above=0.3))
    assert any(w.startswith("train: ACT space is degenerate: chance-level P@1 0.333 > 0.3") for w in stats["warnings"])
