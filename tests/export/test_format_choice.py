"""The shipped format's rule (export.format_choice): CR@1 within a point of fp32, then the fastest."""

from __future__ import annotations

import json

import pytest

from export.format_choice import Measured, choose_format, main


def report(cr: float, p50: float, episodes: int = 200, seed: int = 0) -> dict:
    return {"options": {"episodes": episodes, "seed": seed},
            "summary": {"cr_first": cr, "iou_hit": cr + 0.1,
                        "latency_ms": {"decision.total_ms": {"p50": p50, "p95": p50 * 1.2}}}}


def measured(**figures: tuple[float, float]) -> list[Measured]:
    return [Measured.from_report(name, report(cr, p50)) for name, (cr, p50) in figures.items()]


def test_the_fastest_format_within_one_point_of_fp32_is_chosen():
    got = choose_format(measured(fp32=(0.420, 54.0), int8=(0.395, 45.0), nbits8=(0.410, 50.0)))
    assert got.chosen == "nbits8"  # int8 is faster but 2.5 points under fp32
    assert got.qualified == {"fp32": True, "int8": False, "nbits8": True}


def test_exactly_one_point_under_qualifies_and_fp32_wins_when_it_is_the_fastest():
    assert choose_format(measured(fp32=(0.395, 54.0), int8=(0.385, 45.0))).chosen == "int8"
    fastest = measured(fp32=(0.420, 44.0), int8=(0.420, 45.0), nbits8=(0.42, 50.0))
    assert choose_format(fastest).chosen == "fp32"
    # a quantized bundle that completes more than fp32 qualifies too
    assert choose_format(measured(fp32=(0.40, 54.0), int8=(0.45, 45.0))).chosen == "int8"


def test_reports_without_fp32_or_of_other_episodes_are_refused():
    with pytest.raises(ValueError, match="fp32"):
        choose_format(measured(int8=(0.4, 45.0), nbits8=(0.4, 50.0)))
    mixed = [Measured.from_report("fp32", report(0.4, 54.0)),
             Measured.from_report("int8", report(0.4, 45.0, episodes=20))]
    with pytest.raises(ValueError, match="different episodes"):
        choose_format(mixed)
    with pytest.raises(ValueError, match="int8: not an eval --json report"):
        Measured.from_report("int8", {"options": {"episodes": 200, "seed": 0}, "summary": {"cr_first": 0.4}})


def test_the_command_prints_the_table_and_last_the_chosen_name(tmp_path, capsys):
    paths = {}
    for name, (cr, p50) in {"fp32": (0.42, 54.0), "int8": (0.395, 45.0), "nbits8": (0.41, 50.0)}.items():
        paths[name] = tmp_path / f"{name}.json"
        paths[name].write_text(json.dumps(report(cr, p50)))
    assert main([f"{n}={p}" for n, p in paths.items()]) == 0
    out, err = capsys.readouterr()
    assert out.strip() == "nbits8"
    assert "more than 1 point under fp32" in err and "0.93x fp32" in err
    (tmp_path / "broken.json").write_text("{not json")
    assert main([f"fp32={paths['fp32']}", f"int8={tmp_path / 'broken.json'}"]) == 2
    assert main(["int8"]) == 2
    assert "expected NAME=REPORT" in capsys.readouterr().err
