"""The task manifests shipped in manifests/ match what the generator writes."""

from __future__ import annotations

from pathlib import Path

import yaml

from spot_pipeline.synth.tasks import TASKS

MANIFESTS = Path(__file__).parent.parent / "manifests"


def test_task_manifests_match_the_generator():
    for name, task in TASKS.items():
        manifest = yaml.safe_load((MANIFESTS / f"{name}.yaml").read_text())
        assert manifest["task"] == name
        assert manifest["description"] == task.description
        assert manifest["objects"]["source"]["name"] == task.source
        assert manifest["objects"]["target"]["name"] == task.target


def test_template_is_valid_yaml_with_the_documented_keys():
    template = yaml.safe_load((MANIFESTS / "spot.yaml.template").read_text())
    assert set(template) == {"task", "description", "objects", "demos", "params"}
