"""Episodes: reproducible from (seed, index), disjoint splits, truth consistent with the camera."""

from __future__ import annotations

import pytest

from edge.geometry import bbox_to_action
from edge.sim.episodes import (
    INSTRUCTION_TEMPLATES,
    SPLIT_SCENE_SEEDS,
    EpisodeError,
    EpisodeSettings,
    make_episode,
    make_episodes,
    scene_seed,
)

SETTINGS = EpisodeSettings.from_spec("sim:generate?w=224&h=168&scene_scale=0.5")


def test_same_seed_and_index_give_the_same_episode():
    a, b = make_episode(3, 5, SETTINGS), make_episode(3, 5, SETTINGS)
    assert a.to_dict() == b.to_dict()
    assert make_episode(3, 6, SETTINGS).to_dict() != a.to_dict()
    assert make_episode(4, 5, SETTINGS).to_dict() != a.to_dict()


def test_eval_and_train_scene_seeds_lie_in_disjoint_ranges():
    (elo, ehi), (tlo, thi) = SPLIT_SCENE_SEEDS["eval"], SPLIT_SCENE_SEEDS["train"]
    assert ehi <= tlo or thi <= elo
    for seed in range(5):
        for scene in range(5):
            assert elo <= scene_seed("eval", seed, scene) < ehi
            assert tlo <= scene_seed("train", seed, scene) < thi
    train = EpisodeSettings.from_spec("sim:generate?w=224&h=168&scene_scale=0.5", split="train")
    assert make_episode(0, 0, train).scene_seed != make_episode(0, 0, SETTINGS).scene_seed


def test_truth_is_the_virtual_cameras_box_and_the_geometrys_action():
    episodes = list(make_episodes(1, 24, SETTINGS))
    for ep in episodes:
        cam = ep.open_camera()
        assert cam.targets(ep.start_pose)[ep.label] == ep.truth_box
        assert ep.truth_action == bbox_to_action(ep.truth_box, ep.camera, ep.start_pose)
        assert ep.visible_share >= SETTINGS.min_visible
        assert ep.template in INSTRUCTION_TEMPLATES and ep.label in ep.instruction
        for v, (lo, hi) in zip(ep.start_pose, SETTINGS.limits, strict=True):
            assert lo <= v <= hi
        end = tuple(s + a for s, a in zip(ep.start_pose, ep.truth_action.as_dict().values(), strict=True))
        assert cam.score(ep.label, pose=end).ok  # every episode can be completed
    shares = [ep.visible_share for ep in episodes]
    assert any(s == 1.0 for s in shares) and any(s < 1.0 for s in shares)  # wholly and partly visible
    assert len({ep.scene_seed for ep in episodes}) == 24 // SETTINGS.episodes_per_scene


def test_looks_start_wide_as_the_daemon_starts_them_so_the_frame_alone_determines_the_action():
    import dataclasses

    from edge.daemon.config import EdgeConfig

    assert EdgeConfig().start_pose == "wide"  # every look starts at the widest zoom ...
    episodes = list(make_episodes(1, 12, SETTINGS))
    assert {ep.start_pose[2] for ep in episodes} == {0.0}  # ... and so do the episodes
    assert len({ep.start_pose[:2] for ep in episodes}) == 12
    # A start zoom the frame does not show: the same box needs another action, by up to a factor m(z0).
    zoomed = make_episode(1, 0, dataclasses.replace(SETTINGS, start_zoom=(60.0, 60.0)))
    blind = bbox_to_action(zoomed.truth_box, zoomed.camera, (*zoomed.start_pose[:2], 0.0))
    assert abs(blind.pan_deg) > 1.3 * abs(zoomed.truth_action.pan_deg)


def test_relook_episodes_start_where_the_first_look_at_the_same_target_ended_off_by_an_error():
    import dataclasses

    from edge.geometry import completion

    relooks = dataclasses.replace(SETTINGS, relook_share=1.0)
    pairs = [(make_episode(2, i, SETTINGS), make_episode(2, i, relooks)) for i in range(24)]
    second = [(a, b) for a, b in pairs if b.start_pose != a.start_pose]
    assert len(second) >= 20  # a draw that keeps no completable target leaves the first look
    met = 0
    for first, again in second:
        assert (again.scene_seed, again.label, again.instruction) == (first.scene_seed, first.label,
                                                                      first.instruction)
        end = [s + a for s, a in zip(first.start_pose, first.truth_action.as_dict().values(), strict=True)]
        cm = again.camera
        assert again.start_pose[2] > 0.0  # zoomed in, near where the first look ended
        assert abs(again.start_pose[0] - end[0]) <= 0.3 * cm.hfov_deg_at(again.start_pose[2]) + 0.01
        assert abs(again.start_pose[1] - end[1]) <= 0.3 * cm.vfov_deg_at(again.start_pose[2]) + 0.01
        # The truth is the correction from there, and it completes the look.
        cam = again.open_camera()
        assert cam.targets(again.start_pose)[again.label] == again.truth_box
        assert again.truth_action == bbox_to_action(again.truth_box, cm, again.start_pose)
        moved = [s + a for s, a in zip(again.start_pose, again.truth_action.as_dict().values(), strict=True)]
        assert cam.score(again.label, pose=moved).ok
        met += completion(again.truth_box, cm.width_px, cm.height_px).ok
    assert 0 < met < len(second)  # some already meet the criterion (the re-look's stop), most do not
    # The share draws from its own stream: without re-looks every episode is as it was.
    assert make_episode(2, 3, dataclasses.replace(SETTINGS, relook_share=0.0)) == pairs[3][0]
    half = dataclasses.replace(SETTINGS, relook_share=0.5)
    assert 4 <= sum(make_episode(2, i, half).start_pose[2] > 0 for i in range(24)) <= 20


@pytest.mark.parametrize("spec, words", [
    ("sim:generate?seed=3", "drop seed="),
    ("sim:scene.png", "generated scenes"),
    ("sim:generate?bogus=1", "unknown key"),
])
def test_a_bad_camera_template_names_the_problem(spec, words):
    with pytest.raises(EpisodeError, match=words):
        EpisodeSettings.from_spec(spec)


def test_bad_settings_are_refused():
    with pytest.raises(EpisodeError, match="split"):
        EpisodeSettings(split="test")
    with pytest.raises(EpisodeError, match="start_pan"):
        EpisodeSettings(start_pan=(5.0, -5.0))
    with pytest.raises(EpisodeError, match="relook_share"):
        EpisodeSettings(relook_share=1.5)
    with pytest.raises(EpisodeError, match="no completable target"):
        make_episode(0, 0, EpisodeSettings(start_pan=(160.0, 160.0), start_tilt=(40.0, 40.0)))
