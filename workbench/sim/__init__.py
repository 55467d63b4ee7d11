"""highway-env driving simulator: labelled expert logs (``workbench collect``) and a closed-loop environment.

* :mod:`workbench.sim.highway` - scenario construction (:class:`SimConfig`), the bounded-acceleration ego
  vehicle, world <-> ego <-> pixel transforms, :class:`HighwaySim` (one simulation: observe / advance).
* :mod:`workbench.sim.labels` - the documented rules for controls, meta-action and navigation command.
* :mod:`workbench.sim.policies` - :class:`ExpertPolicy` (IDM + MOBIL), :class:`TeacherPolicy`, :class:`RandomPolicy`, :class:`ScriptedPolicy`.
* :mod:`workbench.sim.view` - the top-down camera: ego-centred heading-up (default) or world-fixed, exact boxes.
* :mod:`workbench.sim.recorder` - frames in the native log format, resumable collection, cluster tasks.
* :mod:`workbench.sim.workers` - explicit per-process simulator state and the warm worker pool.
* :mod:`workbench.sim.stats` - `stats.json`: histograms, episode ends, ACT chance level.
* :mod:`workbench.sim.env` - :class:`ClosedLoopEnv`, the adapter the closed-loop runner drives.

Importing this package does not import highway-env or pygame; the submodules that need them do, after
forcing headless rendering (``SDL_VIDEODRIVER=offscreen``; ``dummy`` renders black frames with highway-env 1.12).
"""

from __future__ import annotations

import os

SCENARIOS: tuple[str, ...] = ("highway", "merge", "roundabout", "intersection")


def ensure_headless() -> None:
    """Make pygame render off-screen (must run before pygame is imported), and keep SDL from taking over
    SIGTERM (it turns it into a quit event nobody reads, so ``kill PID`` would not stop a collection)."""
    if os.environ.get("SDL_VIDEODRIVER") in (None, "", "dummy"):
        os.environ["SDL_VIDEODRIVER"] = "offscreen"
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
