"""The demo a newcomer runs first: it says what the model's measured accuracy leads one to expect and
sets the count against it; `--action-source oracle` completes through the geometry; the saved frames'
legend covers no box and uses no colour the scene draws its objects in."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from edge.cli.main import main
from edge.inference import overlay


def test_the_overlay_colours_are_none_of_the_scene_objects_colours():
    from edge.sim.scene import APPEARANCES

    drawn = (overlay.BOX_BGR, overlay.VIEW_BGR, overlay.GEOMETRY_BGR, overlay.TRUTH_BGR)
    for colour in drawn:
        for label, (scene_colour, _shape) in APPEARANCES.items():
            assert math.dist(colour, scene_colour) > 90, (colour, label, scene_colour)
    assert min(math.dist(a, b) for i, a in enumerate(drawn) for b in drawn[i + 1:]) > 100


def _boxes_free(rect, boxes):
    x1, y1, x2, y2 = rect
    return not any(b[0] < x2 and x1 < b[2] and b[1] < y2 and y1 < b[3] for b in boxes)


@pytest.mark.parametrize("boxes", [
    [(10, 380, 120, 470)],                                   # bottom-left taken
    [(10, 380, 120, 470), (520, 380, 630, 470)],             # both bottom corners taken
    [(10, 380, 120, 470), (520, 380, 630, 470), (520, 40, 630, 120)],
])
def test_the_legend_takes_a_corner_that_covers_no_box(boxes):
    frame = np.full((480, 640, 3), 128, np.uint8)
    items = [("model's box", overlay.BOX_BGR), ("target (true box)", overlay.TRUTH_BGR)]
    img, rect = overlay.place_legend(frame.copy(), items, avoid=boxes, top_margin=30)
    assert img.shape == frame.shape and rect is not None and _boxes_free(rect, boxes)
    assert rect[1] >= 30  # never over the caption band


def test_with_a_box_in_every_corner_the_legend_goes_below_the_frame():
    frame = np.full((480, 640, 3), 128, np.uint8)
    boxes = [(0, 0, 640, 480)]  # a target filling the frame, as after a zoom in
    img, rect = overlay.place_legend(frame.copy(), [("target (true box)", overlay.TRUTH_BGR)], avoid=boxes)
    assert img.shape[0] > 480 and rect[1] >= 480
    assert (img[:480] == frame).all()  # the frame itself is untouched


def test_annotate_keeps_the_legend_off_the_boxes():
    frame = np.full((336, 448, 3), 128, np.uint8)
    truth, box = (5.0, 260.0, 120.0, 330.0), (330.0, 260.0, 440.0, 330.0)  # both bottom corners
    img = overlay.annotate(frame, box=box, truth=truth)
    for b, colour in ((truth, overlay.TRUTH_BGR), (box, overlay.BOX_BGR)):
        x1, y1, _x2, y2 = (round(v) for v in b)
        edge = img[y1 + 1:y2 - 1, x1:x1 + 2]  # the box's left edge is still its own colour
        assert np.all(edge == colour, axis=-1).mean() > 0.9, colour


def test_the_accuracy_file_describes_the_installed_reference_bundle():
    from edge.inference.reference import load_reference_eval, reference_eval_path

    data = json.loads(reference_eval_path().read_text())
    assert {"iou_hit", "cr_first", "episodes", "seed", "bundle_manifest_sha256"} <= set(data)
    ev = load_reference_eval()
    assert ev is not None and ev.current and 0 <= ev.cr_first <= 1 and ev.episodes >= 100
    assert ev.at(1).chance_of_none(3) == pytest.approx((1 - ev.cr_first) ** 3)
    assert ev.at(1).expected(3) == pytest.approx(3 * ev.cr_first)


def test_the_demo_says_what_to_expect_and_sets_the_count_against_it(tmp_path):
    from edge.inference.reference import choose_max_looks, load_reference_eval

    ev = load_reference_eval()
    looks = choose_max_looks(ev.closed_loop)  # the daemon's default on this bundle: the measured choice
    assert looks is not None, "edge/reference_eval.json has no closed_loop figures"
    got = CliRunner().invoke(main, ["demo", "-n", "1", "--out", str(tmp_path / "m")])
    assert got.exit_code == 0, got.output
    lines = got.output.splitlines()
    expect = next(i for i, line in enumerate(lines) if line.startswith("expect: "))
    first_look = next(i for i, line in enumerate(lines) if line.startswith("[1/1]"))
    assert expect < first_look
    assert f"IoU>0.5 {ev.iou_hit:.1%}" in lines[expect] and f"CR@1 {ev.cr_first:.1%}" in lines[expect]
    assert f"over {ev.episodes} episodes" in lines[expect]
    last = next(line for line in lines if line.startswith("completion criterion met"))
    assert f"of 1 at the measured CR@{looks.max_looks} {looks.cr:.1%}" in last
    assert f"each instruction: up to {looks.max_looks} look" in got.output
    one = CliRunner().invoke(main, ["demo", "-n", "1", "--max-looks", "1", "--out", str(tmp_path / "one")])
    assert one.exit_code == 0, one.output
    assert f"of 1 at the measured CR@1 {ev.cr_first:.1%}" in one.output
    assert "up to 1 look (max_looks in the settings)" in one.output


def test_the_oracle_demo_completes_every_look_through_the_geometry(tmp_path):
    got = CliRunner().invoke(main, ["demo", "-n", "2", "--action-source", "oracle", "--out",
                                    str(tmp_path / "o")])
    assert got.exit_code == 0, got.output
    assert got.output.count("MET  (inside frame yes") == 2
    assert "completion criterion met 2/2 (expected 2 of 2)" in got.output
    assert (tmp_path / "o" / "look2-after.jpg").is_file()
