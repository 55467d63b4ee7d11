"""The recorder's per-episode process state (OpenCV threads, cyclic GC) is restored on exit."""

from __future__ import annotations

import gc

import pytest

cv2 = pytest.importorskip("cv2")

from workbench.sim.episode import episode_process_state  # noqa: E402


@pytest.fixture
def restore():
    threads, enabled = cv2.getNumThreads(), gc.isenabled()
    yield
    cv2.setNumThreads(threads)
    gc.enable() if enabled else gc.disable()


def test_sets_and_restores_threads_and_gc(restore):
    cv2.setNumThreads(3)
    gc.enable()
    with episode_process_state():
        assert cv2.getNumThreads() == 1 and not gc.isenabled()
    assert cv2.getNumThreads() == 3 and gc.isenabled()


def test_restores_on_error_and_keeps_a_disabled_gc_disabled(restore):
    cv2.setNumThreads(2)
    gc.disable()
    with pytest.raises(RuntimeError), episode_process_state():
        raise RuntimeError("episode failed")
    assert cv2.getNumThreads() == 2 and not gc.isenabled()
