"""Which episode ends count as a success (runner.episode.success)."""

from __future__ import annotations

import pytest

from workbench.runner.episode import success


@pytest.mark.parametrize(("accident", "end", "ok"), [
    (False, "max_steps", True), (False, "road_end", True), (False, "", True), (False, None, True),
    (False, "blocked", True),  # stopped behind a wreck across the route, with no way round
    (False, "deadlock", False),  # stood still with nothing to wait for
    (True, "collision", False), (True, "off_road", False), (True, "blocked", False),
])
def test_episode_success_by_end(accident, end, ok):
    assert success(accident, end) is ok
