"""One vocabulary: meta-action words, category groups and the DriveLM c-tag grammar."""

from __future__ import annotations

from workbench.agent.vocabulary import (
    ACTION_WORDS,
    CONTROLS,
    META_ACTIONS,
    MOTIONS,
    OBSTACLES,
    TRAFFIC_ELEMENTS,
    VEHICLES,
    VRUS,
    category_group,
    category_noun,
)
from workbench.logs.schema import CATEGORIES


def test_meta_actions_have_words():
    assert tuple(ACTION_WORDS) == META_ACTIONS == ("AC", "DC", "LCL", "LCR", "IDLE", "STOP")
    assert ACTION_WORDS["LCL"] == "change to the left lane"


def test_category_groups_partition_known_categories():
    groups = [VEHICLES, VRUS, CONTROLS, OBSTACLES]
    flat = [c for g in groups for c in g]
    assert len(flat) == len(set(flat)) and set(flat) <= set(CATEGORIES)
    assert set(TRAFFIC_ELEMENTS) == set(CONTROLS) | {"traffic_sign"}
    assert [category_group(c) for c in ("truck", "bicycle", "traffic_cone", "stop_sign", "other")] == \
        ["vehicle", "cyclist", "obstacle", "stop sign", "other"]
    assert category_noun("bicycle") == "cyclist" and category_noun("new_thing") == "new thing"
    assert "stationary" in MOTIONS and "crossing_left_to_right" in MOTIONS
