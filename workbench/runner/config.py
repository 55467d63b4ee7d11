"""Settings of ``workbench drive``: the run (``DriveConfig``), the fast LLM's backend (``LLMConfig``) and the
named driving configurations compared on the same seeds (``PRESETS``).

Configurations (``--configs a,b,...``; default :data:`DEFAULT_CONFIGS`):

=======================  ===============================================================================
``expert``               highway-env's IDM + MOBIL drives the ego (the simulator's expert)
``teacher``              the slow system drives directly: the analytic rule table (the paper's config i)
``random``               uniformly random meta-actions (seeded per episode)
``fast_k0``              the fast LLM with no memories (k = 0)
``fast_tokens``          the fast LLM with the top-k memories by scene token (the bundle's encoder), reflection off
``fast_text``            the same, memories by all-MiniLM-L6-v2 embedding of D (LeapAD's key), reflection off
``fast_tokens_reflect``  ``fast_tokens`` with reflection on: each accident's corrected experiences are appended
                         durably to the bank and retrieved from the next decision on
``fast_random``          the fast LLM shown k random memories (of k different episodes)
``fast_tokens_m90``      ``fast_tokens`` retrieving from a random 90 of the bank's memories (``_m900``: 900)
=======================  ===============================================================================

The last three are the memory ablations (not in the default list): the same seeds, the same model.

Reflection-off configurations retrieve from the exported bank only; reflection-on ones also from every
experience appended to the bundle's log (``BUNDLE/memory/appended.jsonl``, or ``memory_log``), earlier runs'
included — continual learning across runs. Point ``memory_log`` at a fresh file for an experiment that starts
from the exported bank.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from workbench.errors import ConfigError
from workbench.runner.control import PIDConfig
from workbench.runner.slow import SlowLLMConfig
from workbench.sim.presets import SCENARIO_NAMES


@dataclass(frozen=True)
class AgentConfig:
    policy: str  # expert | teacher | random | fast
    k: int | None = None  # memories per decision (None: the bundle's k)
    key: str = "tokens"  # tokens | text | random
    reflection: bool = False
    memory_size: int | None = None  # a random subset of this many bank memories (None: all)


PRESETS: dict[str, AgentConfig] = {
    "expert": AgentConfig("expert"),
    "teacher": AgentConfig("teacher"),
    "random": AgentConfig("random"),
    "fast_k0": AgentConfig("fast", k=0),
    "fast_tokens": AgentConfig("fast"),
    "fast_text": AgentConfig("fast", key="text"),
    "fast_tokens_reflect": AgentConfig("fast", reflection=True),
    "fast_random": AgentConfig("fast", key="random"),
    "fast_tokens_m90": AgentConfig("fast", memory_size=90),
    "fast_tokens_m900": AgentConfig("fast", memory_size=900),
}
DEFAULT_CONFIGS = ["expert", "teacher", "random", "fast_k0", "fast_tokens", "fast_text", "fast_tokens_reflect"]


@dataclass
class LLMConfig:
    """How the fast system's LLM is asked (seconds)."""

    backend: Literal["inprocess", "endpoint"] = "inprocess"
    base_url: str = "http://127.0.0.1:8000/v1"  # endpoint: the server's OpenAI-compatible root
    model: str = "fast-llm"  # endpoint: the served model's name
    api_key_env: str = ""  # endpoint: NAME of the env var holding the key
    max_new_tokens: int = 320  # teacher answers reach ~310 tokens
    # The decision deadline. Simulated time stands still while the model thinks, so this bounds wall-clock
    # latency, not the 0.5 s sim period: 2 CPU cores need seconds per answer for the CPU recipe's model.
    deadline_s: float = 10.0
    threads: int = 1  # torch threads for in-process generation (0: torch's default)

    def validate(self) -> None:
        if self.deadline_s <= 0 or self.max_new_tokens < 1:
            raise ConfigError("llm.deadline_s must be > 0 and llm.max_new_tokens >= 1")


@dataclass
class DriveConfig:
    bundle: str = ""
    out: str = ""
    # cycled over the episodes: simulator scenarios or presets (sim.presets: dilu, dilu-l5d2.5, dilu-l5d3, whose
    # protocol fixes the traffic and the 30 decisions of an episode)
    scenarios: list[str] = field(default_factory=lambda: ["highway"])
    episodes: int = 4  # per configuration, the same seeds for every configuration
    # reflection rounds (runner.rounds): reflection-on configurations re-drive their failed seeds this many times
    # with the memory their reflections grew (the last round re-drives every seed)
    rounds: int = 0
    # fast configurations without reflection drive this many episodes side by side in lockstep, the fast
    # system answering each step's prompts as one batch (runner.episode.run_lockstep); 1: one by one
    batch: int = 1
    seed: int = 0  # base seed; episode i has seed episode_seed(seed, i) (as `workbench collect`)
    # the first episode index driven: episodes first_episode .. first_episode + episodes - 1 of the base seed's
    # sequence (re-drive a stretch of a larger run, e.g. the seeds around one that failed)
    first_episode: int = 0
    steps: int = 40  # decision steps (2 Hz) per episode at most
    configs: list[str] = field(default_factory=lambda: list(DEFAULT_CONFIGS))
    k: int | None = None  # memories per decision for the fast configs (None: the bundle's retrieval.k)
    memory_log: str | None = None  # where appended experiences go (None: BUNDLE/memory/appended.jsonl)
    check_hashes: bool = True  # verify every bundle file's sha256 at load (sizes are always checked)
    queue_m: int = 10  # reflection queue: the last m frames ...
    queue_hz: float = 1.0  # ... at this rate
    plots: bool = True
    video: Literal["off", "failed", "all"] = "off"  # episode videos (runner.video): none, failed episodes, every one
    video_format: Literal["gif", "mp4"] = "gif"
    # Who tracks a meta-action's target speed / lane (runner.control): highway-env's own controllers (the
    # default: the bank's teacher episodes were recorded with them, so a decision means in the loop what it
    # meant in the training data) or the paper's PID controllers (gains in ``pid``). Expert steps use IDM.
    control: Literal["highway", "pid"] = "highway"
    pid: PIDConfig = field(default_factory=PIDConfig)
    # The slow system of reflection-on configurations: the memory builder's analytic reflection, or an
    # OpenAI-compatible endpoint (``reflection_llm.*``) given that builder's reflection prompt (runner.slow).
    reflection: Literal["analytic", "llm"] = "analytic"
    reflection_llm: SlowLLMConfig = field(default_factory=SlowLLMConfig)
    llm: LLMConfig = field(default_factory=LLMConfig)

    def validate(self) -> None:
        if not self.bundle or not self.out:
            raise ConfigError("drive needs --bundle BUNDLE and --out RUN")
        bad = [s for s in self.scenarios if s not in SCENARIO_NAMES]
        if bad or not self.scenarios:
            raise ConfigError(f"scenario(s) {bad or self.scenarios} not in {list(SCENARIO_NAMES)}")
        unknown = [c for c in self.configs if c not in PRESETS]
        if unknown or not self.configs:
            raise ConfigError(f"unknown configuration(s) {unknown or self.configs}; known: {list(PRESETS)}")
        if len(set(self.configs)) != len(self.configs):
            raise ConfigError(f"configs repeat a name: {self.configs}")
        if self.episodes < 1 or self.steps < 1 or self.queue_m < 1 or self.queue_hz <= 0 or self.first_episode < 0:
            raise ConfigError("episodes, steps and queue_m must be >= 1, queue_hz > 0 and first_episode >= 0")
        if self.k is not None and self.k < 0:
            raise ConfigError(f"k must be >= 0, got {self.k}")
        if self.rounds < 0 or self.batch < 1:
            raise ConfigError(f"rounds must be >= 0 and batch >= 1, got {self.rounds} and {self.batch}")
        self.llm.validate()
        self.pid.validate()
        self.reflection_llm.validate()
