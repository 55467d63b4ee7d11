"""The runner's reflection on the simulator itself: the 1 Hz queue runs on the episode's clock, so an accident a
few decisions into an episode is corrected at its first decision when braking there avoids it."""

from __future__ import annotations

from workbench.agent.memory_config import MemoryConfig
from workbench.agent.reflection import reflect_episode
from workbench.agent.teachers import get_teacher
from workbench.logs.schema import Episode
from workbench.runner.agents import Perception
from workbench.runner.reflect import FrameQueue, make_verifier
from workbench.sim.env import ClosedLoopEnv
from workbench.sim.presets import sim_config

# DiLu's road: a lane change to the right at the first decision, 5 m behind a slower lead, ends in a collision
# at the fourth frame (t = 1.5 s). Replayed, braking at the first decision avoids it with 1.7 m to spare; at
# the second it still passes within 0.4 m (not robust). A clock counted back from the crash queues only t = 0.5 s.
SEED, DECISIONS = 155690961, ("LCR", "LCR", "DC")


def test_an_accident_at_the_fourth_decision_is_corrected_at_the_first():
    cfg = MemoryConfig()
    perceive = Perception(cfg)
    with ClosedLoopEnv(config=sim_config("dilu", steps=30)) as env:
        queue = FrameQueue(10, 1.0, env.config.policy_hz)
        obs = env.reset(SEED, episode_id="test-dilu")
        for d in DECISIONS:
            queue.push(obs.frame, obs.image, d, f"I chose {d}.", perceive(obs.frame)[0])
            obs, ev = env.step(d)
        assert ev.collision and obs.frame.index == 3
        queue.push(obs.frame, obs.image, "IDLE", None, "")
        assert queue.start_us == 0
        verifier = make_verifier(env, queue, SEED, cfg.reflection)
        ep = Episode("test-dilu", "highway", "dilu", 2.0, [f for f, _ in queue.frames],
                     extras={"start_timestamp_us": queue.start_us})
        rows = reflect_episode(ep, "drive", "train", cfg, {}, get_teacher("analytic", cfg.analytic), verifier)
    prompt, corrected = rows[0], rows[1:]
    assert [(e["frame_index"], e["decision"]) for e in prompt["queue"]] == [(0, "LCR"), (2, "DC")]
    assert [(r["source_ref"]["frame_index"], r["decision"]) for r in corrected] == [(0, "DC")]
    ex = corrected[0]["extras"]
    assert ex["verified"] and ex["earliest_avoidable"] and ex["original_decision"] == "LCR"
    assert ex["replay"]["control"]["collided"] and ex["replay"]["min_gap_m"] >= 1.0
    assert prompt["verification"]["corrected_at_earliest"] == 1
