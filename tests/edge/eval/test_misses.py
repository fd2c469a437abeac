"""Where the misses are: each first look in exactly one failure mode, each episode in one size row."""

from types import SimpleNamespace

from edge.eval.misses import failure_mode, markdown, where_missed


def _result(side_px: float, iou: float, completed_first: bool, completed: bool | None = None,
            box: object = (0, 0, 1, 1)) -> SimpleNamespace:
    episode = SimpleNamespace(truth_box=(100.0, 100.0, 100.0 + side_px, 100.0 + side_px),
                              camera=SimpleNamespace(width_px=640))
    return SimpleNamespace(episode=episode, box=box, iou=iou, completed_first=completed_first,
                           completed=completed_first if completed is None else completed)


def test_each_first_look_has_one_failure_mode():
    assert failure_mode(_result(40, 0.9, True)) == "completed"
    assert failure_mode(_result(40, 0.0, False)) == "wrong_object"
    assert failure_mode(_result(40, 0.3, False, box=None)) == "wrong_object"  # no box at all
    assert failure_mode(_result(40, 0.3, False)) == "imprecise"
    assert failure_mode(_result(40, 0.5, False)) == "good_box_missed"


def test_size_rows_split_by_the_targets_side_over_the_frame_width():
    results = [_result(20, 0.0, False), _result(31.9, 0.6, False, completed=True),  # < 5% of 640 px
               _result(32, 0.7, True), _result(70, 0.8, True), _result(200, 0.9, True)]
    missed = where_missed(results)
    rows = missed["by_size"]
    assert [r["episodes"] for r in rows] == [2, 1, 0, 1, 1]
    assert rows[0]["cr_first"] == 0.0 and rows[0]["cr"] == 0.5 and rows[0]["iou50"] == 0.5
    assert rows[2]["cr_first"] is None  # an empty row says so, never 0%
    assert missed["modes"] == {"completed": 3, "wrong_object": 1, "imprecise": 0, "good_box_missed": 1}
    text = "\n".join(markdown(missed, input_width=224))
    assert "| 0.0% – 5.0% | 0 – 11 px | 2 | 0% | 50% | 50% |" in text
    assert "| 7.5% – 10.0% | 17 – 22 px | 0 | - | - | - |" in text
