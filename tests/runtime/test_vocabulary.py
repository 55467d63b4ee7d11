"""One vocabulary: meta-action words, category groups and the DriveLM c-tag grammar."""

from __future__ import annotations

import pytest

from workbench.logs.schema import CATEGORIES
from workbench.runtime.vocabulary import (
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
    ctag_ids,
    find_ctags,
    parse_ctag,
)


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


@pytest.mark.parametrize("tag, expected", [
    ("<c1,CAM_FRONT,714.3,503.6>", ("c1", "CAM_FRONT", (714.3, 503.6), 2)),  # all three old patterns
    ("< c12 , CAM_BACK_LEFT ,1,2>", ("c12", "CAM_BACK_LEFT", (1.0, 2.0), 2)),  # spaces (all three)
    ("<c3,CAM_BACK,1142.5,537.5,>", ("c3", "CAM_BACK", (1142.5, 537.5), 3)),  # empty slot (all three)
    ("<c2,CAM_FRONT>", ("c2", "CAM_FRONT", None, 0)),  # no coordinates (reader + instruct patterns)
    ("<c4,CAM_BACK,x,1>", ("c4", "CAM_BACK", None, -1)),  # a slot that is not a number
    ("<c5,CAM_FRONT,1>", ("c5", "CAM_FRONT", None, 1)),
])
def test_ctag_grammar_accepts_every_variant(tag, expected):
    t = parse_ctag(tag)
    assert (t.id, t.camera, t.point, t.num_coords) == expected
    assert find_ctags(f"Is <x> {tag} near {tag}?") == [tag, tag]
    assert ctag_ids(f"what about {tag}") == [expected[0]]


@pytest.mark.parametrize("text", ["not a tag", "<d1,CAM_FRONT,1,2>", "<c1,1,2>", "<c1 CAM_FRONT 1 2>", "<c1,CAM<,1>"])
def test_non_tags_are_rejected(text):
    assert parse_ctag(text) is None and find_ctags(text) == []
