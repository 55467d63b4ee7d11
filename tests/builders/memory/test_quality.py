import json

from workbench.agent.memory import Experience, MemoryBank, SourceRef
from workbench.agent.memory_config import MemoryConfig
from workbench.agent.vocabulary import TRAFFIC_RULES
from workbench.builders.memory.bank import build_memory
from workbench.builders.memory.quality import (
    ends_in_decision,
    fewshot_agreement,
    memory_quality,
    teacher_expert_agreement,
    unsupported_mentions,
)
from workbench.config import load_config
from workbench.logs.schema import NAV_COMMANDS
from workbench.logs.spec import adhoc_spec
from workbench.testing.drive_logs import write_synthetic_logs

D = ("Navigation: follow the lane. Ego drives at 20.0 m/s; the speed limit is 25.0 m/s. Lead vehicle: a car 25 m "
     "ahead in the ego lane, at 15.0 m/s, closing at 5.0 m/s (time gap 1.2 s, time to collision 5.0 s). Left lane: a "
     "crashed truck 12 m ahead in the left lane at 0.0 m/s, closing at 20.0 m/s; not free for a lane change.")


def test_ends_in_decision():
    assert ends_in_decision("… Therefore I should decelerate (DC).", "DC")
    assert not ends_in_decision("… Therefore I should decelerate (DC).", "STOP")
    assert not ends_in_decision("Therefore I should stop (STOP). Also keep the lane.", "STOP")
    assert not ends_in_decision("", None)


def test_unsupported_mentions():
    ok = (f"The lead vehicle is a car 25 m ahead in the ego lane, closing at 5.0 m/s (time gap 1.2 s). "
          f"Rule: {TRAFFIC_RULES['safe_gap']} Therefore I should decelerate (DC).")
    assert unsupported_mentions(ok, D) == []  # "2 s" / "6 s" of the rule sentence are not scene facts
    assert unsupported_mentions("The car is 23 m ahead. (DC).", D) == ["number 23", "car at 23 m"]
    assert unsupported_mentions("The car 12 m ahead blocks me (STOP).", D) == ["car at 12 m"]  # 12 m is the truck
    assert unsupported_mentions("A crashed car is ahead (STOP).", D) == ["object crashed car"]
    assert unsupported_mentions("A pedestrian steps out (STOP).", D) == ["object pedestrian"]
    assert unsupported_mentions("The right lane is free (LCR).", D) == ["lane right"]
    assert unsupported_mentions("The crashed truck 12 m ahead in the left lane (IDLE).", D) == []


def _exp(i, decision, expert=None, episode="a", split="train", description="d"):
    return Experience(id=str(i), source_ref=SourceRef("s", episode, i, i), description=description, ego_text="",
                      reasoning=f"x ({decision}).", decision=decision, split=split, expert_action=expert)


def test_teacher_expert_agreement_and_histogram():
    exps = [_exp(0, "DC", "DC"), _exp(1, "IDLE", "DC"), _exp(2, "AC", "AC"), _exp(3, "STOP", None)]
    t = teacher_expert_agreement(exps)
    assert t["records"] == 3 and t["agreement"] == round(2 / 3, 4)
    assert t["per_expert_class"] == {"AC": 1.0, "DC": 0.5} and t["confusion"]["DC"] == {"DC": 1, "IDLE": 1}
    q = memory_quality(exps, classifiers=False)
    assert q["r_ends_in_s"] == 1.0 and q["decisions"]["STOP"] == 1 and q["decision_shares"]["DC"] == 0.25


def test_fewshot_agreement():
    qs = [_exp(0, "DC"), _exp(1, "DC"), _exp(2, "AC", split="val")]
    ex = [[_exp(9, "DC"), _exp(9, "DC"), _exp(9, "AC")], [_exp(9, "AC")] * 3, [_exp(9, "AC")] * 3]
    out = fewshot_agreement(qs, ex)
    assert out["train"]["all"] == {"queries": 2, "exemplar_share": round((2 / 3) / 2, 4), "majority_match": 0.5}
    assert out["train"]["per_class"]["DC"]["majority_match"] == 0.5 and out["val"]["all"]["exemplar_share"] == 1.0


def test_every_build_writes_quality(tmp_path):
    logs = write_synthetic_logs(tmp_path / "logs", 8, 30, crash_every=4)
    stats = build_memory(adhoc_spec("native", str(logs)), tmp_path / "b",
                         load_config(MemoryConfig, {}, ["fewshot.enabled=true", "fewshot.key=ego"]))
    q = json.loads((tmp_path / "b" / "stats.json").read_text())["quality"]
    assert q == json.loads(json.dumps(stats["quality"]))
    assert q["r_ends_in_s"] == 1.0 and q["r_cites_absent"] == 0.0, q["r_cites_absent_examples"]
    h = q["heldout"]
    assert h["episodes"] == 8 and h["folds"] == 5
    # 8 short episodes are few for a classifier, but D's facts must beat the majority class and the command.
    assert h["facts"]["accuracy"] > h["majority"]["accuracy"] + 0.05 and h["facts"]["accuracy"] > h["command"]["accuracy"]
    assert set(h["command"]) == {"accuracy", "recall"}
    assert q["teacher_expert"]["records"] == stats["records"] and sum(q["rules"].values()) == stats["records"]
    few = stats["fewshot"]["exemplar_decisions"]["ego"]
    assert set(few) >= {"train"} and 0.0 <= few["train"]["all"]["exemplar_share"] <= 1.0
    bank = MemoryBank.load(tmp_path / "b")
    assert all(len(e.extras["facts_vector"]) == len(bank[0].extras["facts_vector"]) for e in bank)


def test_plain_highway_command_alone_predicts_lane_changes_at_chance(tmp_path, capsys):
    """The plain highway scenario has no junction, merge or lane drop: every lane change there is discretionary,
    so a navigation command derived from the driver's own lane change (the answer in the input) would let the
    command alone predict lane changes above chance. The route-only command must not."""
    from workbench.cli import main
    from workbench.logs.native import NativeReader

    sim = tmp_path / "sim"
    assert main(["collect", "--sim", "highway", "--scenario", "highway", "--episodes", "4", "--seed", "21",
                 "--policy", "mix", "--out", str(sim), "--image-size", "64x64", "--no-progress", "--workers", "1"]) == 0
    frames = [f for ep in NativeReader(sim).iter_episodes() for f in ep.frames]
    assert {f.command for f in frames} == {"LANE_FOLLOW"}
    assert sum(f.meta_action in ("LCL", "LCR") for f in frames) >= 4  # the drivers do change lanes
    stats = build_memory(adhoc_spec("native", str(sim)), tmp_path / "b", MemoryConfig())
    lc = stats["quality"]["lane_change_from_command"]
    assert lc["all"]["records"] == lc["discretionary"]["records"] == len(frames)
    assert lc["discretionary"]["lane_changes"] >= 2  # the teacher's own lane changes (overtake, keep right)
    assert lc["discretionary"]["balanced_accuracy"] == lc["chance_balanced_accuracy"] == 0.5
    held = stats["quality"]["heldout"]
    assert held["command"]["recall"].get("LCL", 0.0) <= held["majority"]["recall"].get("LCL", 0.0) + 1e-9
    assert held["command"]["recall"].get("LCR", 0.0) <= held["majority"]["recall"].get("LCR", 0.0) + 1e-9


def test_lane_change_from_command_sees_a_leaked_command():
    """The measure can fail: a command that is the lane change itself scores far above chance."""
    from workbench.builders.memory.quality import lane_change_from_command

    def exp(i, ep, decision, cmd):
        state = [0.0] * 9
        state[NAV_COMMANDS.index(cmd)] = 1.0
        return Experience(id=f"x/{ep}/{i}", source_ref=SourceRef("sim", ep, i, i), description="", ego_text="",
                          reasoning="", decision=decision, ego_state=state)

    exps = [exp(i, f"e{i // 4 % 4}", d, c) for i, (d, c) in enumerate(
        [("LCL", "CHANGE_LANE_LEFT"), ("AC", "LANE_FOLLOW"), ("IDLE", "LANE_FOLLOW"), ("LCR", "CHANGE_LANE_RIGHT")] * 8)]
    lc = lane_change_from_command(exps)
    assert lc["all"]["balanced_accuracy"] == 1.0 and lc["all"]["lane_changes"] == 16
    assert lc["discretionary"]["lane_changes"] == 0 and "skipped" in lc["discretionary"]
