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
    # the analytic teacher decides by the table on the facts D states: re-read from D's text, every S follows
    follow = q["decisions_follow_d"]
    assert follow["records"] == stats["records"] and follow["follows"] == 1.0 and follow["rule_agreement"] == 1.0
    assert follow["unparsed"] == 0 and len(follow["per_decision"]) >= 3
    assert set(q["train_classes"]["counts"]) == {"AC", "DC", "LCL", "LCR", "IDLE", "STOP"}
    assert isinstance(q["warnings"], list) and q["lane_change_reversals"]["decision"]["lane_changes"] >= 0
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


# ------------------------------------------------------------------------------------ checks that can fail

_HEAD = ("Navigation: follow the lane. Ego drives at 20.0 m/s; the speed limit is 25.0 m/s. Braking at the 6.0 m/s² "
         "limit, ego stops within 33 m in 3.3 s. Left lane: none (ego is in the leftmost lane). Right lane: none (ego "
         "is in the rightmost lane). No crossing or oncoming traffic. ")
D_CLEAR = _HEAD + "The ego lane is clear ahead within range."  # below the limit, nothing ahead: AC
D_CLOSE = _HEAD + ("Lead vehicle: a car 10 m ahead in the ego lane, at 12.0 m/s, 13.0 m/s below the speed limit, "
                   "closing at 8.0 m/s (time gap 0.5 s, time to collision 1.2 s).")  # far too close: DC


def _rec(i, decision, description="d", episode="a", split="train", expert=None, **extras):
    e = _exp(i, decision, expert, episode, split, description)
    e.extras.update(extras)
    return e


def test_decisions_follow_d_fails_on_a_contradictory_record():
    from workbench.builders.memory.quality_driving import decisions_follow_d

    good = decisions_follow_d([_rec(0, "AC", D_CLEAR), _rec(1, "DC", D_CLOSE)])
    assert good["records"] == 2 and good["follows"] == 1.0 and good["ok"]
    bad = decisions_follow_d([_rec(0, "AC", D_CLEAR), _rec(1, "AC", D_CLOSE)])  # accelerating 10 m behind a slow car
    assert bad["follows"] == 0.5 and not bad["ok"] and bad["per_decision"] == {"AC": 0.5}
    assert bad["mismatches"] == [{"id": "1", "decision": "AC", "table": "DC", "table_rule": "headway"}]
    # a D that states a different scene than the one S was decided on: the time gap grew, the table says AC
    far = D_CLOSE.replace("10 m ahead", "70 m ahead").replace("time gap 0.5 s, time to collision 1.2 s",
                                                             "time gap 3.5 s, time to collision 8.8 s")
    assert decisions_follow_d([_rec(0, "DC", far)])["mismatches"][0]["table_rule"] != "headway"
    vlm = decisions_follow_d([_rec(0, "AC", "A car is ahead.", description_source="vlm"), _rec(1, "AC", "free text")])
    assert vlm["records"] == 0 and vlm["unparsed"] == 1  # a VLM's D is not parsed; unparseable text is counted
    q = memory_quality([_rec(0, "AC", D_CLEAR), _rec(1, "AC", D_CLOSE)], classifiers=False)
    assert any("follow the rule table" in w for w in q["warnings"])


def test_lane_change_reversals():
    from workbench.builders.memory.quality_driving import lane_change_reversals

    back = lane_change_reversals([_rec(0, "LCL", expert="LCL"), _rec(1, "LCR", expert="LCL"), _rec(2, "IDLE")])
    assert back["decision"] == {"lane_changes": 2, "reversals": 1, "share": 0.5, "episodes": {"s/a": 1},
                                "followed": 0}
    assert back["executed"]["reversals"] == 0 and not back["ok"]
    # S continuing a change D states under way follows the driving policy: its weave is the policy's, not S's
    follows = [_rec(0, "LCL", expert="LCL"), _rec(1, "LCR", expert="LCR"), _rec(2, "IDLE")]
    follows[1].teacher = {"name": "analytic", "rule": "continue", "rule_id": "continue_right"}
    out = lane_change_reversals(follows)
    assert out["decision"]["reversals"] == 0 and out["decision"]["followed"] == 1 and out["ok"]
    assert out["executed"]["reversals"] == 1
    fine = lane_change_reversals([_rec(0, "LCL"), _rec(1, "IDLE"), _rec(2, "LCR"), _rec(3, "LCR", episode="b"),
                                  _rec(4, "LCL", episode="c")])
    assert fine["decision"]["reversals"] == 0 and fine["decision"]["lane_changes"] == 4 and fine["ok"]


def test_executed_vs_decided():
    from workbench.builders.memory.quality_driving import executed_vs_decided

    recs = [_rec(i, "DC", expert="DC" if i < 3 else "IDLE", logged_decision="DC") for i in range(4)]
    recs += [_rec(9, "IDLE", expert="AC", logged_decision="IDLE"), _rec(10, "AC", expert="AC")]  # 10: no logged one
    out = executed_vs_decided(recs)
    assert out["records"] == 5 and out["per_decided_action"] == {"DC": 0.75, "IDLE": 0.0} and not out["ok"]
    assert out["confusion"]["DC"] == {"DC": 3, "IDLE": 1}
    assert executed_vs_decided(recs[:4])["ok"]
    assert "skipped" in executed_vs_decided([_rec(0, "AC", expert="AC")])
    # a DC the next decisions bring to a standstill is labelled STOP: it braked; an AC labelled STOP did not
    stops = executed_vs_decided([_rec(0, "DC", expert="STOP", logged_decision="DC"),
                                 _rec(1, "AC", expert="STOP", logged_decision="AC")])
    assert stops["per_decided_action"] == {"AC": 0.0, "DC": 1.0} and stops["confusion"]["DC"] == {"STOP": 1}
    # a DC during a lane change is labelled LCL (the change goes on): carried out when the ego slowed
    lane = [_rec(i, "DC", expert="LCL", logged_decision="DC") for i in range(3)]
    for e, speed in zip(lane, (20.0, 19.0, 19.5)):
        e.ego_state = [0.0] * 8 + [speed]
    out = executed_vs_decided(lane)  # 20 -> 19 slowed; 19 -> 19.5 did not; the last has no next frame
    assert out["per_decided_action"] == {"DC": round(1 / 3, 4)} and out["confusion"]["DC"] == {"LCL": 3}
    # a STOP from 15 m/s stands only after 2.5 s at 6 m/s², past the label's 2 s look-ahead: labelled DC, carried
    # out when the ego slowed; from 10 m/s a DC label means it did not stop in time
    stop = [_rec(i, "STOP", expert="DC", logged_decision="STOP") for i in range(4)]
    for e, speed in zip(stop, (15.0, 12.5, 10.0, 7.0)):
        e.ego_state = [0.0] * 8 + [speed]
    out = executed_vs_decided(stop)  # 15 -> 12.5 counts; 12.5 -> 10 counts; 10 -> 7 does not; the last has no next
    assert out["per_decided_action"] == {"STOP": 0.5} and out["confusion"]["STOP"] == {"DC": 4}


def test_train_classes_warns_on_a_rare_action():
    from workbench.builders.memory.quality_driving import train_classes

    recs = [_rec(i, a) for i, a in enumerate(["AC", "DC", "IDLE", "STOP", "LCL", "LCR"] * 10)]
    assert train_classes(recs)["ok"]
    recs = [r for r in recs if r.decision != "LCR" or int(r.id) < 6] + [_rec(99, "LCR", split="val")] * 20
    out = train_classes(recs)
    assert out["counts"]["LCR"] == 1 and out["shares"]["LCR"] == round(1 / 51, 4) and out["below_min"] == ["LCR"]
    assert not out["ok"]
    assert "LCR is 2.0% of the training split (< 3%)" in memory_quality(recs, classifiers=False)["warnings"]


def test_view_coverage_fails_when_d_names_what_is_not_drawn():
    from workbench.builders.memory.coverage import view_coverage

    def objs(*drawn):
        return [{"role": "crossing" if k else "lead", "id": f"v{k}", "drawn": x} for k, x in enumerate(drawn)]
    recs = [_rec(i, "IDLE", d_objects=objs(1.0, 1.0), d_conflict=None) for i in range(30)]
    assert view_coverage(recs)["drawn"] == 1.0 and view_coverage(recs)["ok"]
    yielding = _rec(70, "DC", d_objects=objs(1.0, 0.2), d_conflict="v1")
    yielding.teacher = {"rule_id": "yield"}
    out = view_coverage(recs + [yielding])
    assert out["named"] == 62 and out["drawn"] == round(61 / 62, 4) and not out["ok"]  # 98.4 % < 99 %
    assert out["per_role"] == {"crossing": round(30 / 31, 4), "lead": 1.0}
    assert out["yield_object_drawn"] == {"yield": 0.0} and out["frames_all_drawn"] == round(30 / 31, 4)
    assert "skipped" in view_coverage([_rec(0, "AC")])


def test_log_extras_names_and_measures_d_objects():
    from workbench.agent.facts import facts_from_frame
    from workbench.builders.memory.coverage import log_extras
    from workbench.logs.schema import Box3D, Ego, Episode, Frame, Object
    from workbench.sim.view import BevView

    def car(tid, x, y, lane):
        return Object(track_id=tid, category="car", box=Box3D(center=(x, y, 0.75), size=(5.0, 2.0, 1.5)),
                      velocity=(15.0, 0.0), lane_relation=lane)
    frame = Frame(episode_id="e", index=0, timestamp_us=0, token="e/0", ego=Ego(speed=20.0, velocity=(20.0, 0.0)),
                  objects=[car("lead", 30.0, 0.0, "same_lane"), car("left", 56.32, 4.0, "left_lane")],
                  extras={"adjacent_lanes": {"left": True, "right": False}, "decision": "DC"})
    camera = BevView("ego", 160, 352, 5.0, (0.5, 0.8)).describe()  # 56.32 m ahead: half the left car drawn
    ep = Episode(episode_id="e", source="s", frames=[frame], extras={"cameras": {"BEV": camera}})
    out = log_extras(ep, frame, facts_from_frame(frame))
    assert out["logged_decision"] == "DC" and out["d_conflict"] is None
    assert out["d_objects"] == [{"role": "left_ahead", "id": "left", "drawn": 0.5},
                                {"role": "lead", "id": "lead", "drawn": 1.0}]
    bare = Episode(episode_id="e", source="s", frames=[frame])  # no camera entry: the logged 2-D boxes decide
    assert [o["drawn"] for o in log_extras(bare, frame, facts_from_frame(frame))["d_objects"]] == [0.0, 0.0]
