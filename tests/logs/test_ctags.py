from __future__ import annotations

import pytest

from workbench.logs.ctags import ctag_ids, find_ctags, parse_ctag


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
