"""``opticnav skin``'s options: ``--scene`` picks the library's pipeline for the scene."""

from __future__ import annotations

import argparse

import pytest

from opticnav.cli.skin import add_arguments, pipeline_options
from opticnav.skin.pipeline import SkinOptions


def _options(*extra: str) -> SkinOptions:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return pipeline_options(parser.parse_args(["CAP", "--out", "OUT", *extra]))


def test_scene_object_is_the_object_pipeline_and_skin_the_default():
    assert _options() == SkinOptions()
    assert _options("--scene", "skin") == SkinOptions()
    obj = _options("--scene", "object", "--detector", "surf", "--max-distance-mm", "0.5")
    assert obj == SkinOptions.for_objects(detectors=("surf",), max_distance_mm=0.5)
    # what makes it the object's pipeline: no skin blob-shape tests, no density bound
    assert obj.surf.edge_ratio is None and obj.surf.nested_share is None
    assert obj.surf_max_per_cm2 is None and obj.mser_nested_share is None
    assert SkinOptions().surf.edge_ratio is not None


def test_bad_scene_is_a_usage_error():
    with pytest.raises(SystemExit) as e:
        _options("--scene", "dino")
    assert e.value.code == 2
