"""The training harness: recipe dispatch, strict configs, a saved config that reloads unchanged, run folders."""

import copy
from pathlib import Path

import pytest

from workbench.config import to_dict
from workbench.errors import ConfigError, LogError
from workbench.fileio import InUseError
from workbench.train.harness import Run, load_recipe_config, read_metrics

REPO = Path(__file__).resolve().parents[2]
RECIPES = sorted((REPO / "recipes").glob("*.yaml"))


@pytest.mark.parametrize("path", RECIPES, ids=[p.name for p in RECIPES])
def test_every_recipe_loads_strictly_and_opens_with_its_launch_command(path):
    first = path.read_text().splitlines()[0]
    assert first.startswith("# ") and ("workbench train" in first or "torchrun" in first), first
    # The launch line's key=value settings (e.g. the paper recipes' model.path=DIR) are what the recipe needs.
    mod, cfg = load_recipe_config(path, [w for w in first.split() if "=" in w and not w.startswith("-")])
    assert cfg.recipe and hasattr(mod, "train")


def test_saved_config_reloads_unchanged(tmp_path):
    _, cfg = load_recipe_config(REPO / "recipes" / "scene_encoder_cpu.yaml",
                                [f"run.output_dir={tmp_path / 'run'}", "model.pooling=attention", "optim.lr=2e-4",
                                 "data.dataset=some/where"])
    run = Run.open(cfg)
    _, again = load_recipe_config(run.dir / "config.yaml")
    assert to_dict(again) == to_dict(cfg)
    assert again.model.pooling == "attention" and again.optim.lr == pytest.approx(2e-4)


def test_unknown_keys_and_recipes_are_errors(tmp_path):
    with pytest.raises(ConfigError, match="unknown key"):
        load_recipe_config(REPO / "recipes" / "scene_encoder_cpu.yaml", ["model.poolin=max"])
    with pytest.raises(ConfigError, match="unknown recipe"):
        load_recipe_config({"recipe": "no_such_recipe"})
    with pytest.raises(ConfigError, match="recipe"):
        load_recipe_config({"run": {}})


def test_run_folder_is_not_silently_reused_and_resume_checks_the_config(tmp_path):
    _, cfg = load_recipe_config({"recipe": "scene_encoder", "run": {"output_dir": str(tmp_path / "r"),
                                                                     "tensorboard": False}})
    run = Run.open(cfg)
    run.log(1, {"loss": 2.0})
    run.save_checkpoint({"x": 1}, 1)
    run.log(2, {"loss": 1.5})
    with pytest.raises(InUseError, match="in use by PID"):  # one run per folder while it runs
        Run.open(cfg)
    run.close()
    never = copy.deepcopy(cfg)
    never.run.resume = "never"
    with pytest.raises(ConfigError, match="already holds a run"):
        Run.open(never)
    changed = copy.deepcopy(cfg)
    changed.optim.lr = 0.5
    with pytest.raises(ConfigError, match="different config"):
        Run.open(changed)
    resumed = Run.open(cfg)
    state = resumed.load_checkpoint()
    assert state["x"] == 1 and state["step"] == 1
    assert [m["step"] for m in read_metrics(run.dir)] == [1]  # metrics after the checkpoint are cut back
    must = copy.deepcopy(cfg)
    must.run.output_dir, must.run.resume = str(tmp_path / "empty"), "must"
    with pytest.raises(ConfigError, match="no checkpoint"):
        Run.open(must)


def _tiny(tmp_path, **run):
    _, cfg = load_recipe_config({"recipe": "scene_encoder", "run": {"output_dir": str(tmp_path / "r"),
                                                                     "tensorboard": False, **run}})
    return cfg


def test_a_run_killed_before_its_first_checkpoint_starts_again(tmp_path):
    run = Run.open(_tiny(tmp_path))
    run.log(1, {"loss": 2.0})
    run.close()  # killed (or out of disk) before any checkpoint: config.yaml and a metrics row remain
    again = Run.open(_tiny(tmp_path))  # the same command (a Slurm requeue) starts it again
    assert again.latest_checkpoint() is None and read_metrics(again.dir) == []
    again.close()
    changed = _tiny(tmp_path)
    changed.optim.lr = 0.5
    with pytest.raises(ConfigError, match="unfinished run with a different config"):
        Run.open(changed)


def test_a_finished_run_is_not_restarted(tmp_path):
    run = Run.open(_tiny(tmp_path))
    run.close()
    (run.dir / "summary.json").write_text("{}")  # what train() writes when a recipe returns
    with pytest.raises(ConfigError, match="already holds a run"):
        Run.open(_tiny(tmp_path))


def test_a_torn_metrics_line_is_dropped_and_resume_works(tmp_path):
    run = Run.open(_tiny(tmp_path))
    run.log(1, {"loss": 2.0})
    run.save_checkpoint({"x": 1}, 1)
    run.log(2, {"loss": 1.5})
    run.close()
    with open(run.dir / "metrics.jsonl", "a") as fh:
        fh.write('{"step": 3, "lo')  # killed mid-write
    assert [m["step"] for m in read_metrics(run.dir)] == [1, 2]
    resumed = Run.open(_tiny(tmp_path))
    assert resumed.load_checkpoint()["step"] == 1 and [m["step"] for m in read_metrics(run.dir)] == [1]
    resumed.close()
    (run.dir / "metrics.jsonl").write_text('{"step": 1}\n{bad\n{"step": 2}\n')
    with pytest.raises(LogError, match="metrics.jsonl:line 2: malformed metrics row"):
        read_metrics(run.dir)

