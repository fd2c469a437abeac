"""The virtual camera sees its planar scene only in front of itself: a view turned past 90° shows
background, never the scene mirrored (what a bare homography would draw)."""

from __future__ import annotations

import pytest

from edge.sim.virtual_camera import VirtualPTZCamera


@pytest.fixture(scope="module", params=["", "&k1=-0.08"], ids=["ideal", "distorted"])
def camera(request):
    return VirtualPTZCamera.from_spec(f"sim:generate?seed=1&noise=0{request.param}")


@pytest.mark.parametrize("pan", [120.0, 160.0, -160.0])
def test_a_view_away_from_the_scene_is_background(camera, pan):
    assert not camera.render((pan, 0.0, 0.0)).any()


def test_the_scene_ahead_still_renders(camera):
    ahead = camera.render((0.0, 0.0, 0.0))
    assert (ahead.reshape(-1, 3).any(axis=1)).mean() > 0.9  # nearly every pixel sees the scene


@pytest.mark.parametrize("pan", [90.0, -90.0])
def test_at_pan_90_the_half_behind_is_background(camera, pan):
    frame = camera.render((pan, 0.0, 0.0))
    w = frame.shape[1]
    behind = frame[:, w // 2 + 2:] if pan > 0 else frame[:, :w // 2 - 2]
    assert not behind.any()


def test_a_view_half_past_the_plane_keeps_its_front_half(camera):
    # At pan 70° with a 58° lens the rays span about 41°..99°: those past 90° are behind the camera.
    frame = camera.render((70.0, 0.0, 0.0))
    w = frame.shape[1]
    assert not frame[:, int(w * 0.8):].any()  # the right edge: rays past 90°, background
