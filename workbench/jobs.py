"""Job configs: everything one build command needs, as one dataclass, so a run is one YAML file.

Each builder writes its job config to ``OUT/config.yaml``; loading that file back gives an equal job, and
building it again gives the same bytes (``workbench build instruct --config OUT/config.yaml --out OUT2``)::

    instruct:            # InstructConfig (workbench.builders.instruct)
      mode: multi_view
      ...
    spec:                # the dataset spec (workbench.logs.spec.DatasetSpec), inline
      name: nuscenes-mini
      source: nuscenes
      input: samples/nuscenes
      spec_path: /abs/datasets/nuscenes-mini.yaml   # relative paths resolve against this file's folder
      ...

``ContrastiveJob`` and ``MemoryJob`` hold a list ``specs`` (the first one, then each ``--mix``). The collect
command's job config is :class:`workbench.sim.recorder.CollectConfig` itself (``OUT/collect_config.yaml``).

In Python::

    job = load_config(InstructJob, "out/config.yaml", ["instruct.workers=2"])
    build_instruct(job.spec, "out2", job.instruct)
"""

from __future__ import annotations

from dataclasses import dataclass, field

from workbench.agent.memory_config import MemoryConfig
from workbench.builders.contrastive import ContrastiveConfig
from workbench.builders.instruct import InstructConfig
from workbench.logs.spec import DatasetSpec


# kw_only: the builder's section comes first in the file (as the builders write it), the inputs after it.
@dataclass(kw_only=True)
class InstructJob:
    """``workbench build instruct``: one dataset spec and the builder's config."""

    instruct: InstructConfig = field(default_factory=InstructConfig)
    spec: DatasetSpec


@dataclass(kw_only=True)
class ContrastiveJob:
    """``workbench build contrastive``: the specs to mix (at least one) and the builder's config."""

    contrastive: ContrastiveConfig = field(default_factory=ContrastiveConfig)
    specs: list[DatasetSpec]


@dataclass(kw_only=True)
class MemoryJob:
    """``workbench build memory``: the specs (none with ``teacher=import``) and the builder's config."""

    memory: MemoryConfig = field(default_factory=MemoryConfig)
    specs: list[DatasetSpec] = field(default_factory=list)


#: command name (``workbench build NAME``) -> job config class; the builder's section is named like the command.
JOBS: dict[str, type] = {"instruct": InstructJob, "contrastive": ContrastiveJob, "memory": MemoryJob}
