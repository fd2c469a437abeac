"""The output grammar: random walks always parse, every codec value and box is reachable, live
limits hold, forced runs are exact, and bad setups fail with a clear message."""

from __future__ import annotations

import math
import re
from itertools import combinations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from edge.actions import AXES, DEFAULT_VOCABULARY, ActionToken, ActionVocabulary, decode, encode
from edge.inference.grammar import ActionLimits, OutputGrammar

V = DEFAULT_VOCABULARY
QWEN_SPECIALS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>",
                 "<|box_start|>", "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>",
                 "<|vision_end|>", "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>"]
JUNK = ["12", "(1", "),(", "0,", "00", "10", ")<", " 1", "Ġ(", "a", "pan", "(0", "1)", "<|act", "-"]
PUNCT = ["(", ",", ")"]


def make_token_to_id(vocabulary: ActionVocabulary = V, seed: int = 0) -> dict[str, int]:
    """A sparse, shuffled vocabulary: so nothing can rely on particular ids."""
    tokens = [*QWEN_SPECIALS, *PUNCT, *"0123456789", *JUNK, *vocabulary.all_tokens]
    order = np.random.default_rng(seed).permutation(len(tokens))
    return {tokens[i]: 7 + 3 * rank for rank, i in enumerate(order)}


T2I = make_token_to_id()
I2T = {i: t for t, i in T2I.items()}
VOCAB_SIZE = max(T2I.values()) + 5
JUNK_IDS = {T2I[t] for t in JUNK}
AXIS_IDS = {axis: {T2I[t.token] for t in V.tokens if t.axis == axis} for axis in AXES}


def grammar(w: int = 448, h: int = 336, limits: ActionLimits | None = None, t2i=T2I,
            vocab=V) -> OutputGrammar:
    return OutputGrammar(t2i, vocab, w, h, limits=limits)


def random_walk(g: OutputGrammar, rng: np.random.Generator, use_forced: bool = True) -> list[int]:
    """Sample an output with random logits under the grammar's masks."""
    state, out = g.initial_state(), []
    buf = np.empty(VOCAB_SIZE, dtype=bool)
    scale = rng.uniform(0.1, 5.0)
    while not g.is_done(state):
        assert len(out) < 200, "the walk does not end"
        run = g.forced_run(state) if use_forced else []
        for tid in run:
            state = g.advance(state, tid)
        out.extend(run)
        if run:
            continue
        logits = rng.standard_normal(VOCAB_SIZE) * scale
        logits[~g.mask(state, VOCAB_SIZE, out=buf)] = -np.inf
        tid = int(np.argmax(logits))
        state = g.advance(state, tid)
        out.append(tid)
    return out


BOX_RE = re.compile(r"<\|box_start\|>\((\d+),(\d+)\),\((\d+),(\d+)\)<\|box_end\|>(.*)<\|im_end\|>")


def check_output(g: OutputGrammar, ids: list[int], vocab: ActionVocabulary = V, i2t=I2T) -> None:
    """The output is well formed text, parses, and its action decodes with the codec."""
    assert not JUNK_IDS & set(ids)
    text = "".join(i2t[i] for i in ids)
    m = BOX_RE.fullmatch(text)
    assert m, text
    numbers = [m.group(k) for k in range(1, 5)]
    assert all(n == "0" or not n.startswith("0") for n in numbers), text
    x1, y1, x2, y2 = map(int, numbers)
    assert 0 <= x1 < x2 <= g.image_width and 0 <= y1 < y2 <= g.image_height, text
    parsed = g.parse(ids)
    assert parsed.bbox == (x1, y1, x2, y2)
    action_tokens = [i2t[i] for i in ids[ids.index(T2I[vocab.start_token]):-1]] if vocab is V else None
    if action_tokens is not None:
        assert list(parsed.action_tokens) == action_tokens
    assert decode(list(parsed.action_tokens), vocab) == parsed.action
    assert encode(parsed.action, vocab) == list(parsed.action_tokens)


def test_random_walks_parse_and_decode():
    g = grammar()
    rng = np.random.default_rng(1)
    nonzero = dict.fromkeys(AXES, 0)
    for k in range(2000):
        ids = random_walk(g, rng, use_forced=k % 2 == 0)
        check_output(g, ids)
        action = g.parse(ids).action
        for axis in AXES:
            nonzero[axis] += action.value(axis) != 0
    assert all(count > 200 for count in nonzero.values()), nonzero  # the walks explore every axis


def test_parse_without_final_end_of_turn_and_with_numpy_ids():
    g = grammar()
    ids = random_walk(g, np.random.default_rng(2))
    assert g.parse(ids[:-1]) == g.parse(ids) == g.parse(np.asarray(ids, dtype=np.int64))


def _state_after(g: OutputGrammar, texts: list[str]):
    state = g.initial_state()
    for text in texts:
        state = g.advance(state, T2I[text])
    return state


BOX_PREFIX = ["<|box_start|>", "(", "1", ",", "2", ")", ",", "(", "3", ",", "4", ")", "<|box_end|>",
              "<|act_start|>"]


def reachable_axis_values(g: OutputGrammar, axis: str, vocab: ActionVocabulary = V, t2i=T2I) -> list[float]:
    """Every value of `axis` the grammar lets one write (other axes left at 0), by depth-first search."""
    i2t = {i: t for t, i in t2i.items()}
    axis_ids = {t2i[t.token] for t in vocab.tokens if t.axis == axis}
    end_id = t2i[vocab.end_token]
    state = g.initial_state()
    for text in [*BOX_PREFIX[:-1], vocab.start_token]:
        state = g.advance(state, t2i[text])
    found: list[float] = []
    stack = [(state, [])]
    while stack:
        state, path = stack.pop()
        allowed = set(g.allowed_ids(state).tolist())
        if end_id in allowed:
            tokens = [vocab.start_token, *(i2t[i] for i in path), vocab.end_token]
            found.append(decode(tokens, vocab).value(axis))
        stack.extend((g.advance(state, tid), [*path, tid]) for tid in allowed & axis_ids)
    return found


def codec_values(axis: str, vocab: ActionVocabulary = V) -> set[float]:
    spec = vocab.axes[axis]
    lo = -spec.max_quanta if -1 in spec.signs else 0
    return {vocab.from_quanta(axis, q) for q in range(lo, spec.max_quanta + 1)}


@pytest.mark.parametrize(("axis", "count"), [("pan", 599), ("tilt", 599), ("zoom", 1000)])
def test_every_codec_value_is_reachable(axis, count):
    found = reachable_axis_values(grammar(), axis)
    assert len(found) == len(set(found)) == count
    assert set(found) == codec_values(axis)


@pytest.mark.parametrize(("w", "h"), [(13, 7), (10, 11), (1, 1), (2, 100)])
def test_every_box_is_reachable_and_nothing_else(w, h):
    g = grammar(w, h)
    found = set()
    stack = [(g.initial_state(), "")]
    while stack:
        state, text = stack.pop()
        if "<|box_end|>" in text:
            found.add(text)
            continue
        stack.extend((g.advance(state, int(t)), text + I2T[int(t)]) for t in g.allowed_ids(state))
    expected = {f"<|box_start|>({x1},{y1}),({x2},{y2})<|box_end|>"
                for x1, x2 in combinations(range(w + 1), 2) for y1, y2 in combinations(range(h + 1), 2)}
    assert found == expected


def test_box_numbers_have_no_leading_zeros_and_stay_in_the_image():
    g = grammar(1000, 600)
    allowed = lambda texts: {I2T[int(i)] for i in g.allowed_ids(_state_after(g, texts))}  # noqa: E731
    start = ["<|box_start|>", "("]
    assert allowed(start) == set("0123456789")
    assert allowed([*start, "0"]) == {","}  # "0" is complete; "01" is not a number
    assert allowed([*start, "9", "9", "9"]) == {","}  # x1 <= 999 so that x2 <= 1000 fits
    assert allowed([*start, "1", "0", "0"]) == {","}  # "1000" would be > x1's max 999
    corner2 = [*start, "5", ",", "6", ")", ",", "("]
    assert "0" not in allowed(corner2) and "5" in allowed(corner2)  # x2 > 5: "5" leads to 50..
    assert allowed([*corner2, "5"]) == set("0123456789")  # x2 = 5 is not > x1 = 5
    assert allowed([*corner2, "1", "0", "0"]) == {"0", ","}  # 100 or 1000
    assert allowed([*corner2, "1", "0", "0", "0"]) == {","}
    y2 = [*corner2, "7", ","]  # y1 = 6, so 7 <= y2 <= 600
    assert allowed([*y2, "6", "0"]) == {"0", ")"}
    assert allowed([*y2, "6"]) == set("0123456789")  # y2 = 6 is not > y1


def test_junk_and_multi_char_tokens_are_never_allowed():
    g = grammar()
    rng = np.random.default_rng(3)
    for _ in range(200):
        state = g.initial_state()
        while not g.is_done(state):
            ids = g.allowed_ids(state)
            assert not JUNK_IDS & set(ids.tolist())
            state = g.advance(state, int(rng.choice(ids)))


def test_forced_runs_are_exactly_where_one_token_is_legal():
    g = grammar(64, 48)
    rng = np.random.default_rng(4)
    forced_seen = 0
    for _ in range(300):
        state = g.initial_state()
        while not g.is_done(state):
            ids = g.allowed_ids(state)
            run = g.forced_run(state)
            if len(ids) == 1:
                forced_seen += 1
                assert run and run[0] == ids[0]
                probe = state
                for tid in run:
                    legal = g.allowed_ids(probe)
                    assert legal.tolist() == [tid]
                    probe = g.advance(probe, tid)
                assert g.is_done(probe) or len(g.allowed_ids(probe)) > 1  # maximal
                assert g.advance_through(state, run) == probe
            else:
                assert run == []
            state = g.advance(state, int(rng.choice(ids)))
    assert forced_seen > 300


def test_forced_run_examples():
    g = grammar()
    ids = lambda texts: [T2I[t] for t in texts]  # noqa: E731
    assert g.forced_run(g.initial_state()) == ids(["<|box_start|>", "("])
    after_y2 = _state_after(g, [*BOX_PREFIX[:10], "3", "3", "6"])  # y2 = 336 = H: cannot grow
    assert g.forced_run(after_y2) == ids([")", "<|box_end|>", "<|act_start|>"])
    after_zoom = _state_after(g, [*BOX_PREFIX, "<|zoom+1|>"])  # the last coin of the last axis
    assert g.forced_run(after_zoom) == ids(["<|act_end|>", "<|im_end|>"])
    assert g.forced_run(_state_after(g, [*BOX_PREFIX, "<|zoom+2|>"])) == []  # +1 or close
    after_end = _state_after(g, [*BOX_PREFIX, "<|act_end|>"])
    assert g.forced_run(after_end) == ids(["<|im_end|>"])
    assert g.forced_run(g.advance(after_end, T2I["<|im_end|>"])) == []
    # A 1x1 image and limits that leave one action: the whole output is one forced run.
    whole = ["<|box_start|>", "(", "0", ",", "0", ")", ",", "(", "1", ",", "1", ")", "<|box_end|>",
             "<|act_start|>", "<|pan-10|>", "<|pan-2|>", "<|pan-0.5|>", "<|zoom+20|>", "<|act_end|>",
             "<|im_end|>"]
    one = grammar(1, 1, ActionLimits(pan=(-12.5, -12.5), tilt=(0, 0), zoom=(20, 20)))
    assert one.forced_run(one.initial_state()) == ids(whole)
    assert one.parse(ids(whole)).action.as_dict() == {"pan_deg": -12.5, "tilt_deg": 0.0, "zoom_units": 20.0}


@pytest.mark.parametrize("separator", [(")", ",", "("), ("),", "("), (")", ",("), ("),(",)])
def test_every_split_of_the_corner_separator(separator):
    t2i = dict(T2I)
    for extra in separator:
        t2i.setdefault(extra, max(t2i.values()) + 2)
    g = OutputGrammar(t2i, V, 448, 336, corner_separator=separator)
    i2t = {i: t for t, i in t2i.items()}
    state = g.initial_state()
    for text in ["<|box_start|>", "(", "1", ",", "2"]:
        state = g.advance(state, t2i[text])
    assert {i2t[int(i)] for i in g.allowed_ids(state)} == {*"0123456789", separator[0]}
    state = g.advance(state, t2i[separator[0]])
    assert [i2t[i] for i in g.forced_run(state)] == list(separator[1:])
    written = ["<|box_start|>", "(", "1", ",", "2", *separator, "3", ",", "4", ")", "<|box_end|>",
               "<|act_start|>", "<|pan+1|>", "<|act_end|>", "<|im_end|>"]
    out = g.parse([t2i[t] for t in written])
    assert out.bbox == (1, 2, 3, 4) and out.action.pan_deg == 1.0
    with pytest.raises(ValueError, match="does not spell"):
        OutputGrammar(t2i, V, 448, 336, corner_separator=(")", "("))


def test_after_zoom_plus_one_the_action_may_only_close():
    g = grammar()
    state = _state_after(g, [*BOX_PREFIX, "<|zoom+1|>"])
    assert {I2T[int(i)] for i in g.allowed_ids(state)} == {"<|act_end|>"}


def _within(value: float, interval: tuple[float, float]) -> bool:
    return interval[0] <= value <= interval[1]


interval_st = st.one_of(
    st.none(),
    st.tuples(st.floats(-35, 35, allow_nan=False), st.floats(0, 20, allow_nan=False)).map(
        lambda t: (t[0], t[0] + t[1])),
    st.floats(-31, 31, allow_nan=False).map(lambda v: (round(v, 1), round(v, 1))),  # zero-width
)
zoom_st = st.one_of(st.none(), st.tuples(st.floats(-10, 1100), st.floats(0, 400)).map(
    lambda t: (t[0], t[0] + t[1])))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pan=interval_st, tilt=interval_st, zoom=zoom_st, seed=st.integers(0, 2**31))
def test_with_limits_no_accepted_output_leaves_them(pan, tilt, zoom, seed):
    limits = ActionLimits(pan=pan, tilt=tilt, zoom=zoom)
    try:
        g = grammar(limits=limits)
    except ValueError as exc:
        assert "contains no value the codec can write" in str(exc)
        # ... and truly none: some axis has no representable value inside its interval.
        assert any(not any(_within(v, limits.interval(a)) for v in codec_values(a)) for a in AXES)
        return
    rng = np.random.default_rng(seed)
    for _ in range(25):
        ids = random_walk(g, rng)
        check_output(g, ids)
        action = g.parse(ids).action
        for axis in AXES:
            assert _within(action.value(axis), limits.interval(axis)), (axis, action, limits)


@settings(max_examples=25, deadline=None)
@given(axis=st.sampled_from(AXES), lo=st.floats(-32, 1001, allow_nan=False), width=st.floats(0, 30))
def test_with_limits_every_value_inside_stays_reachable(axis, lo, width):
    interval = (lo, lo + width)
    inside = {v for v in codec_values(axis) if _within(v, interval)}
    assume(inside)
    g = grammar(limits=ActionLimits(**{axis: interval}))
    found = reachable_axis_values(g, axis)
    assert set(found) == inside and len(found) == len(inside)


def test_zero_width_limits_and_axes_that_must_move():
    g = grammar(limits=ActionLimits(pan=(0, 0), tilt=(0.0, 0.0), zoom=(0, 0)))
    state = _state_after(g, BOX_PREFIX)
    assert g.forced_run(state) == [T2I["<|act_end|>"], T2I["<|im_end|>"]]
    # tilt must be 5..10 degrees up: neither closing nor zoom may come before a tilt token.
    g = grammar(limits=ActionLimits(tilt=(5, 10)))
    after_open = {I2T[int(i)] for i in g.allowed_ids(_state_after(g, BOX_PREFIX))}
    assert "<|act_end|>" not in after_open and not any("zoom" in t for t in after_open)
    assert {t for t in after_open if "tilt" in t} == {"<|tilt+5|>", "<|tilt+10|>"}
    after_pan = {I2T[int(i)] for i in g.allowed_ids(_state_after(g, [*BOX_PREFIX, "<|pan+1|>"]))}
    assert "<|act_end|>" not in after_pan and "<|tilt+5|>" in after_pan


def test_limits_round_to_the_codec_resolution_exactly():
    # 0.3 must mean three tenths (not 0.29999... -> two): both ends land on the 0.1 grid as written.
    g = grammar(limits=ActionLimits(pan=(0.3, 0.3), tilt=(0, 0), zoom=(0, 0)))
    assert reachable_axis_values(g, "pan") == [0.3]
    g = grammar(limits=ActionLimits(pan=(-math.inf, -29.9), zoom=(998.5, math.inf)))
    assert reachable_axis_values(g.with_limits(ActionLimits(pan=(-math.inf, -29.9))), "pan") == [-29.9]
    assert reachable_axis_values(g, "pan") == []  # zoom must be 999 here, so pan alone never closes
    assert g.limits.quanta_interval(V, "zoom") == (999, 999)


def test_with_limits_shares_tables_and_keeps_the_original():
    g = grammar()
    limited = g.with_limits(ActionLimits(pan=(0, 0)))
    state = _state_after(g, BOX_PREFIX)
    assert T2I["<|pan+1|>"] in g.allowed_ids(state)
    assert T2I["<|pan+1|>"] not in limited.allowed_ids(state)
    assert limited._trie is g._trie
    assert g.with_limits(None).limits == ActionLimits()


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"pan": (1, 0)}, r"ActionLimits.pan = \(1.0, 0.0\) has lo > hi"),
    ({"tilt": (math.nan, 1)}, r"ActionLimits.tilt .* contains NaN"),
    ({"zoom": 5}, r"ActionLimits.zoom = 5 is not a \(lo, hi\) pair"),
    ({"zoom": ("a", "b")}, r"ActionLimits.zoom .* not a \(lo, hi\) pair"),
])
def test_bad_limits_are_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ActionLimits(**kwargs)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"pan": (0.31, 0.39)}, r"ActionLimits.pan = \(0.31, 0.39\) contains no value.*steps of 0.1"),
    ({"tilt": (30, 40)}, r"ActionLimits.tilt .* contains no value.*29.9"),
    ({"zoom": (-5, -1)}, r"ActionLimits.zoom .* contains no value.*zoom units"),
    ({"zoom": (2.2, 2.8)}, r"ActionLimits.zoom .* contains no value"),
])
def test_limits_with_no_representable_value_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        grammar(limits=ActionLimits(**kwargs))


def test_missing_tokens_are_named():
    t2i = dict(T2I)
    del t2i["("], t2i["7"], t2i["<|zoom+5|>"]
    with pytest.raises(ValueError, match=r"lacks single tokens for \['\(', '7', '<\|zoom\+5\|>'\]"):
        OutputGrammar(t2i, V, 448, 336)
    with pytest.raises(ValueError, match=r"lacks single tokens for \['<\|end\|>'\]"):
        OutputGrammar(T2I, V, 448, 336, end_of_turn="<|end|>")


def test_bad_setup_is_rejected():
    t2i = dict(T2I)
    t2i["<|act_end|>"] = t2i["<|act_start|>"]
    with pytest.raises(ValueError, match="one id to several grammar tokens"):
        OutputGrammar(t2i, V, 448, 336)
    for size in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="image_width"):
            OutputGrammar(T2I, V, size, 336)
    with pytest.raises(ValueError, match="vocab_size 10 is too small"):
        grammar().mask(grammar().initial_state(), 10)
    with pytest.raises(ValueError, match="vocab_size 10 is too small"):
        grammar().logits_mask_fn(10)


def test_illegal_tokens_are_named_and_lose_nothing():
    g = grammar()
    start = g.initial_state()
    with pytest.raises(ValueError, match=r"token id \d+ \('12'\) is not allowed after the start.*box_start"):
        g.advance(start, T2I["12"])
    assert g.allowed_ids(start).tolist() == [T2I["<|box_start|>"]]  # the state is a value: unchanged
    x1 = _state_after(g, ["<|box_start|>", "(", "0"])
    with pytest.raises(ValueError, match=r"\('5'\) is not allowed in x1 \(digits so far: 0\)"):
        g.advance(x1, T2I["5"])
    with pytest.raises(ValueError, match=r"token id 99999 is not allowed"):
        g.advance(x1, 99999)
    with pytest.raises(ValueError, match=r"output token 3: .*\('\)'\)"):
        g.parse([T2I[t] for t in ["<|box_start|>", "(", "1", ")"]])
    with pytest.raises(ValueError, match=r"incomplete: it stops in y1 \(digits so far: 2\)"):
        g.parse([T2I[t] for t in ["<|box_start|>", "(", "1", ",", "2"]])
    done = g.advance(_state_after(g, [*BOX_PREFIX, "<|act_end|>"]), T2I["<|im_end|>"])
    assert g.is_done(done) and len(g.allowed_ids(done)) == 0
    with pytest.raises(ValueError, match="already complete"):
        g.advance(done, T2I["<|im_end|>"])
    with pytest.raises(ValueError, match="after the end of turn"):
        g.parse([T2I[t] for t in [*BOX_PREFIX, "<|act_end|>", "<|im_end|>", "<|im_end|>"]])
    # Non-canonical and out-of-order action tokens are refused like the codec refuses them.
    for bad in (["<|pan+2|>", "<|pan+2|>", "<|pan+1|>"], ["<|tilt+1|>", "<|pan+1|>"],
                ["<|pan+1|>", "<|pan-1|>"], ["<|pan+0.5|>", "<|pan+5|>"], ["<|pan+20|>", "<|pan+10|>"]):
        with pytest.raises(ValueError, match="not allowed after the action tokens"):
            g.parse([T2I[t] for t in [*BOX_PREFIX, *bad, "<|act_end|>", "<|im_end|>"]])
        with pytest.raises(ValueError):
            decode(["<|act_start|>", *bad, "<|act_end|>"])


def test_allowed_arrays_are_read_only_and_masks_match():
    g = grammar()
    state = g.initial_state()
    ids = g.allowed_ids(state)
    with pytest.raises(ValueError):
        ids[0] = 1
    buf = np.ones(VOCAB_SIZE, dtype=bool)
    mask = g.mask(state, VOCAB_SIZE, out=buf)
    assert mask is buf and np.flatnonzero(mask).tolist() == ids.tolist()
    assert set(g.all_ids.tolist()) == set(T2I.values()) - JUNK_IDS - {T2I[t] for t in QWEN_SPECIALS} | {
        T2I[t] for t in ("<|box_start|>", "<|box_end|>", "<|im_end|>")}


def test_logits_mask_fn_matches_the_state_machine():
    g = grammar()
    fn = g.logits_mask_fn(VOCAB_SIZE)
    rng = np.random.default_rng(5)
    for _ in range(30):
        ids = random_walk(g, rng)
        state = g.initial_state()
        for k, tid in enumerate(ids):
            assert np.array_equal(fn(ids[:k]), g.mask(state, VOCAB_SIZE))
            state = g.advance(state, tid)
        after = fn(ids)  # done: only the end of turn, so a padded row keeps a finite logit
        assert np.flatnonzero(after).tolist() == [T2I["<|im_end|>"]]
        assert np.array_equal(fn(ids[:3]), g.mask(_state_after(g, [I2T[i] for i in ids[:3]]), VOCAB_SIZE))
    with pytest.raises(ValueError, match="not allowed"):
        fn([T2I["12"]])


def renamed_vocabulary() -> ActionVocabulary:
    """The default meanings under other names, in another file order."""
    tokens = [ActionToken(f"<act_{k}>", t.axis, t.sign, t.place, t.coin)
              for k, t in enumerate(reversed(V.tokens))]
    return ActionVocabulary("<act_open>", "<act_close>", tokens,
                            {"pan": "29.9", "tilt": "29.9", "zoom": "999"})


def edited_vocabulary() -> ActionVocabulary:
    """Another structure: pan up to ±9.9 in 0.1 with coins {5,2,1}/{5,2,1}, tilt whole degrees with a
    tens place of coin 1 only, zoom 0..59 with coins {5,1} for tens and {5,2,1} for units."""
    tokens = []
    for sign in (1, -1):
        tokens += [ActionToken(f"<p{sign:+}e{p}c{c}>", "pan", sign, p, c) for p in (0, -1) for c in (5, 2, 1)]
        tokens += [ActionToken(f"<t{sign:+}e{p}c{c}>", "tilt", sign, p, c)
                   for p, coins in ((1, (1,)), (0, (5, 2, 1))) for c in coins]
    tokens += [ActionToken(f"<z{p}c{c}>", "zoom", 1, p, c)
               for p, coins in ((1, (5, 1)), (0, (5, 2, 1))) for c in coins]
    return ActionVocabulary("<a>", "</a>", tokens, {"pan": "9.9", "tilt": "19", "zoom": "59"})


@pytest.mark.parametrize("make", [renamed_vocabulary, edited_vocabulary])
def test_other_vocabularies_work_unchanged(make, tmp_path):
    vocab = make()
    vocab.save(tmp_path / "actions.json")
    vocab = ActionVocabulary.load(tmp_path / "actions.json")
    t2i = make_token_to_id(vocab, seed=9)
    i2t = {i: t for t, i in t2i.items()}
    g = OutputGrammar(t2i, vocab, 100, 80)
    rng = np.random.default_rng(6)
    for _ in range(300):
        ids = random_walk(g, rng)
        text = "".join(i2t[i] for i in ids)
        parsed = g.parse(ids)
        assert list(parsed.action_tokens) == [i2t[i] for i in ids[ids.index(t2i[vocab.start_token]):-1]], text
        assert decode(list(parsed.action_tokens), vocab) == parsed.action
    for axis in AXES:
        found = reachable_axis_values(g, axis, vocab, t2i)
        assert sorted(found) == sorted(codec_values(axis, vocab))


def test_edited_vocabulary_limits():
    vocab = edited_vocabulary()
    t2i = make_token_to_id(vocab, seed=9)
    g = OutputGrammar(t2i, vocab, 100, 80, limits=ActionLimits(tilt=(-12.5, 3.7), zoom=(33, 41)))
    found = sorted(reachable_axis_values(g.with_limits(ActionLimits(tilt=(-12.5, 3.7))), "tilt", vocab, t2i))
    assert found == [float(v) for v in range(-12, 4)]
    rng = np.random.default_rng(7)
    for _ in range(100):
        action = g.parse(random_walk(g, rng)).action
        assert -12 <= action.tilt_deg <= 3 and 33 <= action.zoom_units <= 41


def test_quanta_interval_in_codec_steps():
    # Inclusive bounds on the codec's grid: -1.25 rounds in to -1.2, 2.05 down to 2.0.
    limits = ActionLimits(pan=(-1.25, 2.05), zoom=(0.5, 10.5))
    assert limits.quanta_interval(V, "pan") == (-12, 20)
    assert limits.quanta_interval(V, "zoom") == (1, 10)
    assert limits.quanta_interval(V, "tilt") == (-299, 299)
