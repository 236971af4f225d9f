"""The training configs ship inside the package (cogpose/configs = the repository's configs/) and are found by
the path the docs use, also from another working directory."""

from __future__ import annotations

from pathlib import Path

import pytest

from cogpose.config import config_dir, load_yaml, resolve_config_path
from cogpose.errors import InputError

REPO = Path(__file__).resolve().parents[1]


def test_shipped_configs_are_the_repository_configs():
    assert config_dir().resolve() == (REPO / "configs").resolve()
    assert (config_dir() / "train_cpu_small.yaml").is_file()


def test_config_paths_resolve_outside_a_checkout(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    want = config_dir() / "train_cpu_ship.yaml"
    for name in ("configs/train_cpu_ship.yaml", "train_cpu_ship.yaml", "train_cpu_ship"):
        assert resolve_config_path(name) == want
    assert resolve_config_path("configs/ablations/A1_argmax.yaml") == config_dir() / "ablations" / "A1_argmax.yaml"
    assert load_yaml("configs/train_cpu_ship.yaml")  # its base: resolves next to the shipped file
    local = tmp_path / "configs" / "train_cpu_ship.yaml"  # a file that exists wins over the shipped one
    local.parent.mkdir()
    local.write_text("train: {}\n")
    assert resolve_config_path("configs/train_cpu_ship.yaml") == Path("configs/train_cpu_ship.yaml")
    with pytest.raises(InputError, match="shipped configs: .*train_cpu_small.yaml"):
        resolve_config_path("configs/no_such.yaml")


def test_feature_recipes_load_as_their_configs():
    """Every feature recipe under configs/backbone and configs/descriptor loads into its dataclass (a key the
    recipe does not have is an error there)."""
    from cogpose.config import load_recipe
    from cogpose.train.backbone_tune import BackboneTuneConfig
    from cogpose.train.descriptor import DescriptorTrainConfig
    from cogpose.train.novel_tune import NovelTuneConfig

    kinds = {"xfeat_mnv2_tune.yaml": BackboneTuneConfig, "xfeat_mnv2_novel.yaml": NovelTuneConfig}
    files = sorted((REPO / "configs" / "backbone").glob("*.yaml"))
    assert {f.name for f in files} == set(kinds)
    for f in files:
        assert isinstance(load_recipe(kinds[f.name], str(f)), kinds[f.name])
    for f in sorted((REPO / "configs" / "descriptor").glob("*.yaml")):
        assert isinstance(load_recipe(DescriptorTrainConfig, str(f)), DescriptorTrainConfig)
    novel = load_recipe(NovelTuneConfig, str(REPO / "configs" / "backbone" / "xfeat_mnv2_novel.yaml"), ["steps=7"])
    assert novel.steps == 7 and novel.jitter_deg == 30.0
