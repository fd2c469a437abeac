"""The action vocabulary and the hierarchical codec (edge/actions.py)."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from edge.actions import (
    DEFAULT_VOCABULARY,
    Action,
    ActionToken,
    ActionVocabulary,
    clamp,
    decode,
    encode,
)

V = DEFAULT_VOCABULARY
QWEN_SPECIALS = {"<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>",
                 "<|box_start|>", "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>",
                 "<|vision_end|>", "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>"}
PAN_VALUES = [q / 10 for q in range(-299, 300)]
ZOOM_VALUES = [float(z) for z in range(1000)]


def body(action: Action) -> list[str]:
    return encode(action)[1:-1]


def test_default_vocabulary_has_43_unique_tokens_clear_of_qwen_specials():
    assert len(V) == len(V.all_tokens) == len(set(V.all_tokens)) == 43
    assert not QWEN_SPECIALS & set(V.all_tokens)
    per_axis = {axis: sum(t.axis == axis for t in V.tokens) for axis in ("pan", "tilt", "zoom")}
    assert per_axis == {"pan": 16, "tilt": 16, "zoom": 9}


@pytest.mark.parametrize(("action", "tokens"), [
    (Action(), []),
    (Action(-12.5, 0, 0), ["<|pan-10|>", "<|pan-2|>", "<|pan-0.5|>"]),  # tens 1, units 2, tenths 5
    (Action(12.5, 0, 0), ["<|pan+10|>", "<|pan+2|>", "<|pan+0.5|>"]),
    (Action(29.9, 0, 0), ["<|pan+20|>", "<|pan+5|>", "<|pan+2|>", "<|pan+2|>", "<|pan+0.5|>", "<|pan+0.2|>",
                          "<|pan+0.2|>"]),
    (Action(0, 3.8, 0), ["<|tilt+2|>", "<|tilt+1|>", "<|tilt+0.5|>", "<|tilt+0.2|>", "<|tilt+0.1|>"]),
    (Action(0, -0.1, 0), ["<|tilt-0.1|>"]),
    (Action(0, -7, 0), ["<|tilt-5|>", "<|tilt-2|>"]),
    (Action(0, 0, 999), ["<|zoom+500|>", "<|zoom+200|>", "<|zoom+200|>", "<|zoom+50|>", "<|zoom+20|>",
                         "<|zoom+20|>", "<|zoom+5|>", "<|zoom+2|>", "<|zoom+2|>"]),
    (Action(0, 0, 406), ["<|zoom+200|>", "<|zoom+200|>", "<|zoom+5|>", "<|zoom+1|>"]),
    (Action(-20, 10, 90), ["<|pan-20|>", "<|tilt+10|>", "<|zoom+50|>", "<|zoom+20|>", "<|zoom+20|>"]),
    (Action(0.05, -0.05, 0.5), ["<|pan+0.1|>", "<|tilt-0.1|>", "<|zoom+1|>"]),  # half away from zero
    (Action(0.04, -0.04, 0.4), []),
    (Action(1.25, 0, 0), ["<|pan+1|>", "<|pan+0.2|>", "<|pan+0.1|>"]),  # 1.25 as written rounds to 1.3
])
def test_hand_written_examples(action, tokens):
    assert body(action) == tokens
    assert encode(action)[0] == "<|act_start|>" and encode(action)[-1] == "<|act_end|>"
    # decode returns the value on the codec grid
    expected = Action(*(V.from_quanta(a, V.to_quanta(a, action.value(a))) for a in ("pan", "tilt", "zoom")))
    assert decode(encode(action)) == expected


def test_every_digit_uses_greedy_coins():
    expected = {0: [], 1: [1], 2: [2], 3: [2, 1], 4: [2, 2], 5: [5], 6: [5, 1], 7: [5, 2], 8: [5, 2, 1],
                9: [5, 2, 2]}
    spec = V.axes["pan"]
    for digit, coins in expected.items():
        assert spec.digit_coins(0, digit) == coins
        assert spec.digit_coins(-1, digit) == coins
    assert spec.digit_coins(1, 2) == [2] and spec.digit_coins(1, 1) == [1]


@pytest.mark.parametrize("axis", ["pan", "tilt"])
def test_round_trip_every_pan_and_tilt_value(axis):
    seen = set()
    for value in PAN_VALUES:
        action = Action(**{f"{axis}_deg": value})
        tokens = encode(action)
        assert decode(tokens) == action
        assert all(axis in t for t in tokens[1:-1])
        assert len(tokens) - 2 <= 2 + 3 + 3  # tens {2,1} at most 2 coins, others at most 3
        seen.add(tuple(tokens))
    assert len(seen) == 599


def test_round_trip_every_zoom_value():
    seen = {tuple(encode(Action(zoom_units=z))) for z in ZOOM_VALUES}
    assert len(seen) == 1000
    for z in ZOOM_VALUES:
        assert decode(encode(Action(zoom_units=z))) == Action(zoom_units=z)


@given(pan=st.sampled_from(PAN_VALUES), tilt=st.sampled_from(PAN_VALUES), zoom=st.sampled_from(ZOOM_VALUES))
def test_round_trip_combined(pan, tilt, zoom):
    action = Action(pan, tilt, zoom)
    tokens = encode(action)
    assert decode(tokens) == action
    axes = [V.token(t).axis for t in tokens[1:-1]]
    assert axes == sorted(axes, key=("pan", "tilt", "zoom").index)  # pan, then tilt, then zoom


@given(st.floats(-29.94, 29.94), st.floats(0, 999.49))
def test_encode_rounds_to_the_nearest_step(pan, zoom):
    decoded = decode(encode(Action(pan, 0, zoom)))
    assert abs(decoded.pan_deg - pan) <= 0.05 + 1e-9
    assert abs(decoded.zoom_units - zoom) <= 0.5 + 1e-9


@pytest.mark.parametrize(("action", "match"), [
    (Action(30.0, 0, 0), r"pan = 30.0° is outside the codec's range \[-29.9, 29.9\]"),
    (Action(-29.96, 0, 0), r"pan = -29.96° is outside .*29.9"),  # rounds to -30.0
    (Action(0, 45, 0), r"tilt = 45.*29.9"),
    (Action(0, 0, -1), r"zoom = -1.* is negative; zoom accepts 0 to 999"),
    (Action(0, 0, -0.4), r"zoom = -0.4.* is negative"),  # zoom only increases, even a little
    (Action(0, 0, 1000), r"zoom = 1000.*\[0, 999\]"),
    (Action(0, 0, 999.5), r"zoom = 999.5.*999"),
    (Action(math.nan, 0, 0), r"pan = nan is not a finite number"),
    (Action(0, math.inf, 0), r"tilt = inf is not a finite number"),
    (Action(0, 0, -math.inf), r"zoom = -inf is not a finite number"),
    (Action(1e300, 0, 0), r"pan = 1e\+300° is outside .*29.9"),  # too big for Decimal's quantize
    (Action(0, 0, 1e30), r"zoom = 1e\+30 units is outside .*999"),
])
def test_encode_rejects_values_it_cannot_write(action, match):
    with pytest.raises(ValueError, match=match):
        encode(action)


S, E = "<|act_start|>", "<|act_end|>"


@pytest.mark.parametrize(("tokens", "match"), [
    ([S, "<|pan+3|>", E], r"unknown action token '<\|pan\+3\|>'"),
    ([S, "<|pan+2|>", "<|pan+2|>", "<|pan+1|>", E], r"pan tokens .* are not canonical; 5.0 is written"),
    ([S, "<|pan+1|>", "<|pan-1|>", E], r"two signs on pan"),
    ([S, "<|tilt+1|>", "<|pan+1|>", E], r"axes must come as pan, tilt, zoom"),
    ([S, "<|pan+0.5|>", "<|pan+5|>", E], r"places must go from high to low"),
    ([S, "<|zoom+1|>", "<|zoom+2|>", E], r"coins from large to small"),
    ([S, "<|pan+20|>", "<|pan+20|>", E], r"sum to 40.0, beyond the limit 29.9"),
    (["<|pan+1|>", E], r"must open with '<\|act_start\|>'"),
    ([], r"must open with"),
    ([S, "<|pan+1|>"], r"not closed with '<\|act_end\|>'"),
    ([S, E, "<|pan+1|>"], r"tokens after '<\|act_end\|>'"),
    ([S, "<|box_start|>", E], r"unknown action token '<\|box_start\|>'"),
    ([S, S, E], r"unknown action token '<\|act_start\|>'"),
])
def test_decode_rejects_bad_sequences(tokens, match):
    with pytest.raises(ValueError, match=match):
        decode(tokens)


def test_clamp_is_explicit_and_lands_inside_the_codec():
    assert clamp(Action(45, -45, 5000)) == Action(29.9, -29.9, 999)
    assert clamp(Action(-3.2, 1.5, -7)) == Action(-3.2, 1.5, 0.0)
    assert clamp(Action(math.inf, -math.inf, math.inf)) == Action(29.9, -29.9, 999)
    assert decode(encode(clamp(Action(31, -30, 1200)))) == Action(29.9, -29.9, 999)
    with pytest.raises(ValueError, match="tilt is NaN"):
        clamp(Action(0, math.nan, 0))
    with pytest.raises(ValueError):
        encode(Action(31, 0, 0))  # encode itself never clamps


def test_actions_json_round_trip(tmp_path):
    path = tmp_path / "actions.json"
    V.save(path)
    loaded = ActionVocabulary.load(path)
    assert loaded == V and hash(loaded) == hash(V)
    assert loaded.all_tokens == V.all_tokens
    assert json.loads(path.read_text())["format"] == 1
    for value in (-12.5, 0.1, 29.9):
        assert loaded.encode(Action(value, -value, 7)) == V.encode(Action(value, -value, 7))


def test_renamed_tokens_work_by_editing_the_file(tmp_path):
    data = V.to_dict()
    data["start_token"], data["end_token"] = "<act>", "</act>"
    for k, token in enumerate(data["tokens"]):
        token["token"] = f"<a{k:02d}>"
    path = tmp_path / "actions.json"
    path.write_text(json.dumps(data))
    renamed = ActionVocabulary.load(path)
    assert renamed != V
    for action in (Action(-12.5, 3.8, 406), Action(29.9, -29.9, 999), Action()):
        tokens = renamed.encode(action)
        assert tokens[0] == "<act>" and tokens[-1] == "</act>"
        assert all(t.startswith(("<a", "</a")) for t in tokens)
        assert decode(tokens, renamed) == action == decode(encode(action))
        # the same meaning, position by position
        meanings = [(t.axis, t.sign, t.place, t.coin) for t in map(renamed.token, tokens[1:-1])]
        assert meanings == [(t.axis, t.sign, t.place, t.coin) for t in map(V.token, encode(action)[1:-1])]


def test_other_structure_from_the_file():
    # A vocabulary with zoom up to 59 in coins {5,1} for tens: the codec follows the data.
    tokens = [ActionToken(f"<p{s}{p}{c}>", "pan", s, p, c)
              for s in (1, -1) for p in (0, -1) for c in (5, 2, 1)]
    tokens += [ActionToken(f"<t{s}{p}{c}>", "tilt", s, p, c)
               for s in (1, -1) for p in (0,) for c in (5, 2, 1)]
    tokens += [ActionToken(f"<z{p}{c}>", "zoom", 1, p, c)
               for p, cs in ((1, (5, 1)), (0, (5, 2, 1))) for c in cs]
    vocab = ActionVocabulary("<a>", "</a>", tokens, {"pan": "9.9", "tilt": 9, "zoom": 59})
    assert vocab.encode(Action(0, 0, 49)) == ["<a>", "<z11>", "<z11>", "<z11>", "<z11>", "<z05>", "<z02>",
                                              "<z02>", "</a>"]
    for z in range(60):
        assert vocab.decode(vocab.encode(Action(zoom_units=z))).zoom_units == z
    with pytest.raises(ValueError, match=r"zoom = 60.*\[0, 59\]"):
        vocab.encode(Action(zoom_units=60))


@pytest.mark.parametrize(("edit", "match"), [
    (lambda d: d.update(format=2), r"format 2 is not supported; expected 1"),
    (lambda d: d.pop("tokens"), r"malformed vocabulary"),
    (lambda d: d["tokens"][0].update(token=d["tokens"][1]["token"]),
     r"duplicate token strings \['<\|pan\+10\|>'\]"),
    (lambda d: d["tokens"][0].update(axis="roll"), r"unknown axis 'roll'"),
    (lambda d: d["tokens"][0].update(sign=2), r"sign 2; expected 1 or -1"),
    (lambda d: d["tokens"][0].update(coin=10), r"coin 10; expected 1..9"),
    (lambda d: d["max_abs"].update(pan="30.05"), r"max_abs 30.05 for 'pan' is not a positive multiple"),
    (lambda d: d["max_abs"].update(zoom="1000"), r"max_abs 1000 for 'zoom' needs a place above"),
    (lambda d: d["max_abs"].pop("tilt"), r"no max_abs for axis 'tilt'"),
    (lambda d: d.update(tokens=[t for t in d["tokens"] if t["token"] != "<|zoom+1|>"]), r"lacks coin 1"),
    (lambda d: d.update(end_token=""), r"empty token string"),
])
def test_bad_vocabulary_files_name_the_problem(tmp_path, edit, match):
    data = V.to_dict()
    edit(data)
    path = tmp_path / "actions.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=match) as info:
        ActionVocabulary.load(path)
    assert str(path) in str(info.value)


def test_not_json_names_the_file(tmp_path):
    path = tmp_path / "actions.json"
    path.write_text("{not json")
    with pytest.raises(ValueError, match=r"actions.json: not valid JSON"):
        ActionVocabulary.load(path)


def test_action_value_and_dict():
    action = Action(1.5, -2.0, 30)
    assert [action.value(a) for a in ("pan", "tilt", "zoom")] == [1.5, -2.0, 30]
    assert action.as_dict() == {"pan_deg": 1.5, "tilt_deg": -2.0, "zoom_units": 30}
    with pytest.raises(AttributeError):
        action.pan_deg = 3  # frozen
