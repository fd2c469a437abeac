"""The daemon's default `max_looks` (a look whose request names none): chosen from the closed-loop figures
measured on the running bundle, else the paper's single pass; a setting wins."""

from __future__ import annotations

import json

import pytest

from edge.daemon.config import ConfigError, load_config
from edge.daemon.looks import default_max_looks
from edge.inference import reference
from edge.inference.reference import ClosedLoopFigure, choose_max_looks


def figures(*crs):
    return tuple(ClosedLoopFigure(k, cr, float(k)) for k, cr in enumerate(crs, start=1))


def test_the_rule_takes_the_fewest_looks_within_two_points_of_the_best():
    assert choose_max_looks(figures(0.665, 0.845, 0.875)).max_looks == 3  # 2 looks: 3 points short
    assert choose_max_looks(figures(0.665, 0.860, 0.875)).max_looks == 2  # 1.5 points: not worth a third
    assert choose_max_looks(figures(0.96, 0.97, 0.97)).max_looks == 1     # a model that grounds: one pass
    assert choose_max_looks(()) is None


@pytest.fixture
def measured(tmp_path, monkeypatch):
    """A bundle manifest and an accuracy file naming it, with closed-loop figures."""
    manifest = tmp_path / "manifest.json"
    manifest.write_text('{"format_version": 1}')
    import hashlib

    data = {"iou_hit": 0.69, "cr_first": 0.665, "episodes": 200, "seed": 0,
            "bundle_manifest_sha256": hashlib.sha256(manifest.read_bytes()).hexdigest(),
            "closed_loop": {"1": {"cr": 0.665, "looks_mean": 1.0}, "2": {"cr": 0.845, "looks_mean": 2.0},
                            "3": {"cr": 0.875, "looks_mean": 2.305, "episode_ms": 444.5}}}
    path = tmp_path / "reference_eval.json"
    path.write_text(json.dumps(data))
    monkeypatch.setattr(reference, "reference_eval_path", lambda: path)
    return manifest


def test_auto_takes_the_measured_choice_on_the_bundle_it_was_measured_on(measured, tmp_path):
    looks, why = default_max_looks(0, measured)
    assert looks == 3 and "CR@3 87.5% at 2.31 looks" in why and "200 held-out episodes" in why
    other = tmp_path / "other.json"
    other.write_text('{"format_version": 1, "another": "build"}')
    looks, why = default_max_looks(0, other)
    assert looks == 1 and "single pass" in why
    assert default_max_looks(0, None)[0] == 1


def test_a_setting_wins_over_the_figures(measured):
    assert default_max_looks(2, measured) == (2, "max_looks in the settings")


def test_max_looks_setting_is_checked(tmp_path):
    assert load_config(None, {"max_looks": 3}, default_path=tmp_path / "none").max_looks == 3
    for bad in (-1, 11, 2.5):
        toml = tmp_path / "edge.toml"
        toml.write_text(f"max_looks = {bad}\n")
        with pytest.raises(ConfigError, match="max_looks"):
            load_config(toml, default_path=tmp_path / "none")
