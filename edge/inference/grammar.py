"""The output grammar: a state machine over token ids that says what the model may write next.

EyeVLA writes the target's box in Qwen2.5-VL notation, then the action, then ends its turn:

    <|box_start|>(x1,y1),(x2,y2)<|box_end|> <|act_start|> pan tilt zoom tokens <|act_end|> <|im_end|>

Box coordinates are whole pixels of the MODEL INPUT image (W x H), written without leading zeros,
with 0 <= x1 < x2 <= W and 0 <= y1 < y2 <= H. The "),(" between the corners is written as the
tokenizer itself writes it (`corner_separator`, from `corner_separator_tokens(tokenize)`): a byte-level
BPE like Qwen's merges it into one token, and that is the token a fine-tuned model learned to emit.
The action part accepts exactly the canonical sequences `edge.actions` decodes; it is built from the
vocabulary's AxisSpec data (one trie per axis), so an edited `actions.json` works unchanged.

Masks come from the tokenizer's own vocabulary (`token_to_id`, e.g. `tokenizers.Tokenizer.get_vocab()`),
never from hard-coded ids. Digits, "(", "," and ")" must each be one token; other multi-character
tokens such as "12" or ")," are never allowed (but the corner separator's own), so each output text has
exactly one accepted token sequence.

Live limits (`ActionLimits`) remove every token after which no completion stays inside them.

Speed: every state's allowed ids are a cached, read-only numpy array, so a mask step is a couple
of dict lookups (bench/bench_grammar.py prints the figure).
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from decimal import ROUND_CEILING, ROUND_FLOOR, Decimal
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from edge.actions import AXES, Action, ActionVocabulary

DIGITS: tuple[str, ...] = tuple("0123456789")
OPEN, COMMA, CLOSE = "(", ",", ")"
CORNER_SEPARATOR = CLOSE + COMMA + OPEN  # "),(" between the box's two corners

# Phases of the output, in the order they are written.
(_BOX_START, _OPEN1, _X1, _Y1, _MID_COMMA, _OPEN2, _X2, _Y2, _BOX_END, _ACT_START, _ACTION,
 _END_OF_TURN, _DONE) = range(13)
_NUMBER_PHASES = (_X1, _Y1, _X2, _Y2)
_PHASE_NAMES = {
    _BOX_START: "the start of the output", _OPEN1: "<|box_start|>", _X1: "x1", _Y1: "y1",
    _MID_COMMA: "the first corner", _OPEN2: "the comma between corners", _X2: "x2", _Y2: "y2",
    _BOX_END: "the second corner", _ACT_START: "the box", _ACTION: "the action tokens",
    _END_OF_TURN: "the action", _DONE: "the end of turn",
}
_TERMINATOR_BIT = 1 << 10  # in a number's allowed-symbol bitmask: bits 0..9 are the digits
_ACTION_END = -1  # the "next node" of the action-closing token


class GrammarState(NamedTuple):
    """Where the output stands. Opaque to callers: get one from `initial_state()` / `advance()`.

    `prefix` is the number being written (-1 before its first digit); `x1`, `y1` are carried to
    bound x2 and y2; `node` is the action trie node while in the action part.
    """

    phase: int
    prefix: int = -1
    x1: int = -1
    y1: int = -1
    node: int = -1


@dataclass(frozen=True)
class GrammarOutput:
    """A parsed output: the box in model-input pixels and the action it writes."""

    bbox: tuple[int, int, int, int]  # (x1, y1, x2, y2), pixels of the model input image
    action: Action
    action_tokens: tuple[str, ...]  # opening and closing action tokens included


@dataclass(frozen=True)
class ActionLimits:
    """Live bounds on the action: relative pan/tilt in degrees, zoom increase in zoom units.

    Each field is an inclusive interval (lo, hi) or None for the codec's whole range; ±inf means
    unbounded on that side. An action is inside when each value, rounded to the codec's resolution,
    lies in its interval. Build it from the mount's soft limits minus its current position.
    """

    pan: tuple[float, float] | None = None
    tilt: tuple[float, float] | None = None
    zoom: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        for axis in AXES:
            interval = getattr(self, axis)
            if interval is None:
                continue
            try:
                lo, hi = (float(v) for v in interval)
            except (TypeError, ValueError):
                raise ValueError(f"ActionLimits.{axis} = {interval!r} is not a (lo, hi) pair of "
                                 f"numbers") from None
            if math.isnan(lo) or math.isnan(hi):
                raise ValueError(f"ActionLimits.{axis} = {interval!r} contains NaN")
            if lo > hi:
                raise ValueError(f"ActionLimits.{axis} = ({lo}, {hi}) has lo > hi; give (lo, hi) "
                                 f"with lo <= hi")
            object.__setattr__(self, axis, (lo, hi))

    def interval(self, axis: str) -> tuple[float, float]:
        """The (lo, hi) interval of one axis; (-inf, inf) when unbounded."""
        value = getattr(self, axis)
        return value if value is not None else (-math.inf, math.inf)

    def contains(self, action: Action) -> bool:
        """Whether every value of `action` lies in its interval (as given, no rounding)."""
        return all(lo <= action.value(axis) <= hi for axis in AXES for lo, hi in [self.interval(axis)])

    def quanta_interval(self, vocabulary: ActionVocabulary, axis: str) -> tuple[int, int]:
        """The interval of one axis in the codec's resolution steps, cut to what the codec can write.

        ValueError when no value the codec can write lies inside.
        """
        spec = vocabulary.axes[axis]
        codec_lo = -spec.max_quanta if -1 in spec.signs else 0
        lo, hi = self.interval(axis)
        lo_q = codec_lo if lo == -math.inf else _to_steps(lo, spec.resolution_exp, ROUND_CEILING)
        hi_q = spec.max_quanta if hi == math.inf else _to_steps(hi, spec.resolution_exp, ROUND_FLOOR)
        lo_q, hi_q = max(lo_q, codec_lo), min(hi_q, spec.max_quanta)
        if lo_q > hi_q:
            unit = " zoom units" if axis == "zoom" else "°"
            raise ValueError(
                f"ActionLimits.{axis} = {self.interval(axis)} contains no value the codec can write "
                f"(range [{vocabulary.from_quanta(axis, codec_lo)}, {spec.max_abs}]{unit} in steps of "
                f"{spec.resolution}); widen the interval or pass None for this axis")
        return lo_q, hi_q


def _to_steps(value: float, exp: int, rounding: str) -> int:
    # Decimal of str() so 0.3 means 0.3 (3 steps), not 0.29999... (2 steps).
    steps = Decimal(str(value)).scaleb(-exp).to_integral_value(rounding)
    return int(max(min(steps, Decimal(10**9)), Decimal(-(10**9))))


@lru_cache(maxsize=1 << 16)
def _number_bits(prefix: int, lo: int, hi: int) -> int:
    """Which symbols may follow a number prefix (-1 = no digit yet) so it can still end in [lo, hi]:
    bit d for digit d, `_TERMINATOR_BIT` for ending the number here. No leading zeros."""
    bits = _TERMINATOR_BIT if prefix >= 0 and lo <= prefix <= hi else 0
    if prefix == 0:  # "0" is complete; "01" would be a leading zero
        return bits
    for digit in range(10):
        if prefix < 0:
            ok = lo <= 0 <= hi if digit == 0 else _can_extend(digit, lo, hi)
        else:
            ok = _can_extend(prefix * 10 + digit, lo, hi)
        if ok:
            bits |= 1 << digit
    return bits


def _can_extend(prefix: int, lo: int, hi: int) -> bool:
    """Whether some number that starts with the digits of `prefix` (> 0) lies in [lo, hi]."""
    span = 1
    while prefix * span <= hi:  # numbers prefix*span .. prefix*span + span - 1
        if prefix * span + span - 1 >= lo:
            return True
        span *= 10
    return False


class _ActionTrie:
    """One trie per axis over the canonical token ids of every value the codec can write.

    Nodes are numbered across axes. A node knows its axis, its value in resolution steps if a
    canonical sequence ends there (the root: 0, nothing written), its children by token id, and the
    sorted values of every sequence through it (for limit checks).
    """

    def __init__(self, vocabulary: ActionVocabulary, ids: Mapping[str, int]):
        self.axis_of: list[int] = []
        self.value_of: list[int | None] = []
        self.children: list[dict[int, int]] = []
        self.values_below: list[list[int]] = []
        self.roots: list[int] = []
        for axis_index, axis in enumerate(AXES):
            spec = vocabulary.axes[axis]
            root = self._new_node(axis_index)
            self.roots.append(root)
            lowest = -spec.max_quanta if -1 in spec.signs else 0
            for quanta in range(lowest, spec.max_quanta + 1):  # ascending, so values_below stay sorted
                node = root
                self.values_below[node].append(quanta)
                for text in vocabulary.axis_tokens(axis, quanta):
                    tid = ids[text]
                    child = self.children[node].get(tid)
                    if child is None:
                        child = self.children[node][tid] = self._new_node(axis_index)
                    node = child
                    self.values_below[node].append(quanta)
                self.value_of[node] = quanta

    def _new_node(self, axis_index: int) -> int:
        self.axis_of.append(axis_index)
        self.value_of.append(None)
        self.children.append({})
        self.values_below.append([])
        return len(self.axis_of) - 1


class OutputGrammar:
    """The constrained decoder's state machine over token ids (see the module docstring).

    `token_to_id` maps token strings to ids (the tokenizer's vocabulary); it must hold the box and
    end-of-turn tokens, "(" "," ")" and the ten digits as single tokens, and every action token.
    `image_width`, `image_height`: the model input image in pixels (the box's bounds).
    `limits`: live bounds on the action; `with_limits()` makes a copy with other bounds cheaply.
    `corner_separator`: the tokens that write "),(" between the corners, as the tokenizer splits it
    (`corner_separator_tokens`); default one token a character.

    Use: `s = g.initial_state()`; while not `g.is_done(s)`: pick a token from `g.allowed_ids(s)`
    (or take the whole `g.forced_run(s)`), `s = g.advance(s, token)`. `g.parse(ids)` checks and
    reads a whole output.
    """

    def __init__(self, token_to_id: Mapping[str, int], vocabulary: ActionVocabulary, image_width: int,
                 image_height: int, *, box_start: str = "<|box_start|>", box_end: str = "<|box_end|>",
                 end_of_turn: str = "<|im_end|>", limits: ActionLimits | None = None,
                 corner_separator: Sequence[str] = (CLOSE, COMMA, OPEN)):
        for name, size in (("image_width", image_width), ("image_height", image_height)):
            if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1:
                raise ValueError(f"{name} = {size!r}: expected a whole number of pixels >= 1 "
                                 f"(the model input image's size)")
        self.vocabulary = vocabulary
        self.image_width, self.image_height = int(image_width), int(image_height)
        self.box_start, self.box_end, self.end_of_turn = box_start, box_end, end_of_turn
        self._token_to_id = token_to_id
        self.corner_separator = tuple(corner_separator)
        if "".join(self.corner_separator) != CORNER_SEPARATOR or not all(self.corner_separator):
            raise ValueError(f"corner_separator {self.corner_separator!r} does not spell "
                             f"{CORNER_SEPARATOR!r} in non-empty tokens")
        ids = self._required_ids(token_to_id)
        self._box_start_id, self._box_end_id, self._eot_id = ids[box_start], ids[box_end], ids[end_of_turn]
        self._act_start_id, self._act_end_id = ids[vocabulary.start_token], ids[vocabulary.end_token]
        self._comma_id, self._close_id = ids[COMMA], ids[CLOSE]
        # y1 ends with the separator's first token; the rest (0 to 2 tokens) is forced, in the phases
        # _MID_COMMA then _OPEN2 (2 left), _OPEN2 alone (1 left), or none (straight to x2).
        self._y1_end_id = ids[self.corner_separator[0]]
        rest = list(self.corner_separator[1:])
        self._after_y1 = (_X2, _OPEN2, _MID_COMMA)[len(rest)]
        mid_texts = {_MID_COMMA: rest[0] if len(rest) == 2 else COMMA, _OPEN2: rest[-1] if rest else OPEN}
        self._digit_of = {ids[d]: i for i, d in enumerate(DIGITS)}
        self._digit_ids = [ids[d] for d in DIGITS]
        self._action_text = {ids[t]: t for t in vocabulary.all_tokens}
        self._fixed = {phase: _frozen([ids[text]]) for phase, text in (
            (_BOX_START, box_start), (_OPEN1, OPEN), (_MID_COMMA, mid_texts[_MID_COMMA]),
            (_OPEN2, mid_texts[_OPEN2]),
            (_BOX_END, box_end), (_ACT_START, vocabulary.start_token), (_END_OF_TURN, end_of_turn))}
        self._fixed[_DONE] = _frozen([])
        self._all_ids = _frozen(sorted(set(ids.values())))
        self._trie = _ActionTrie(vocabulary, ids)
        self._number_ids: dict[tuple[int, int], np.ndarray] = {}
        self._set_limits(limits)

    # ------------------------------------------------------------------ construction
    def _required_ids(self, token_to_id: Mapping[str, int]) -> dict[str, int]:
        needed = list(dict.fromkeys([self.box_start, self.box_end, self.end_of_turn, OPEN, COMMA, CLOSE,
                                     *self.corner_separator, *DIGITS, *self.vocabulary.all_tokens]))
        missing = [t for t in needed if t not in token_to_id]
        if missing:
            raise ValueError(
                f"the tokenizer vocabulary lacks single tokens for {missing}; the grammar needs the box "
                f"and end-of-turn tokens, '(', ',', ')', the digits 0-9 and every action token as one "
                f"token each (add the action tokens with add_tokens(..., special_tokens=True), or fix "
                f"the names in actions.json)")
        ids = {t: int(token_to_id[t]) for t in needed}
        by_id: dict[int, list[str]] = {}
        for text, tid in ids.items():
            by_id.setdefault(tid, []).append(text)
        shared = {tid: texts for tid, texts in by_id.items() if len(texts) > 1}
        if shared:
            raise ValueError(f"the tokenizer vocabulary gives one id to several grammar tokens: {shared}")
        if any(tid < 0 for tid in ids.values()):
            negative = {t: i for t, i in ids.items() if i < 0}
            raise ValueError(f"negative token ids in the vocabulary: {negative}")
        return ids

    def _set_limits(self, limits: ActionLimits | None) -> None:
        self.limits = limits if limits is not None else ActionLimits()
        self._bounds_q = [self.limits.quanta_interval(self.vocabulary, axis) for axis in AXES]
        self._zero_ok = [lo <= 0 <= hi for lo, hi in self._bounds_q]
        self._action_steps: dict[int, tuple[np.ndarray, dict[int, int]]] = {}

    def with_limits(self, limits: ActionLimits | None) -> OutputGrammar:
        """A grammar like this one with other live limits; shares the tries and number tables."""
        clone = object.__new__(OutputGrammar)
        clone.__dict__.update(self.__dict__)
        clone._set_limits(limits)
        return clone

    # ------------------------------------------------------------------ the state machine
    def initial_state(self) -> GrammarState:
        """The state before the first output token."""
        return GrammarState(_BOX_START)

    def is_done(self, state: GrammarState) -> bool:
        """Whether the output is complete (the end-of-turn token was written)."""
        return state.phase == _DONE

    def allowed_ids(self, state: GrammarState) -> np.ndarray:
        """The token ids legal from `state`: a sorted, read-only int64 array (empty when done)."""
        phase = state.phase
        if phase == _ACTION:
            return self._action_step(state.node)[0]
        fixed = self._fixed.get(phase)
        if fixed is not None:
            return fixed
        lo, hi, term = self._number_bounds(state)
        return self._number_ids_for(_number_bits(state.prefix, lo, hi), term)

    def mask(self, state: GrammarState, vocab_size: int, out: np.ndarray | None = None) -> np.ndarray:
        """A bool array of `vocab_size` (the logits' width), True where the token is legal.

        Pass `out` (a bool array of that size) to fill it in place instead of allocating.
        """
        ids = self.allowed_ids(state)
        if vocab_size <= self._all_ids[-1]:
            raise ValueError(f"vocab_size {vocab_size} is too small: the grammar uses token id "
                             f"{int(self._all_ids[-1])}; pass the logits' last dimension")
        if out is None:
            out = np.zeros(vocab_size, dtype=bool)
        else:
            out[:] = False
        out[ids] = True
        return out

    def advance(self, state: GrammarState, token_id: int) -> GrammarState:
        """The state after writing `token_id`; ValueError naming the token if it is not legal."""
        tid = int(token_id)
        phase = state.phase
        if phase == _ACTION:
            nxt = self._action_step(state.node)[1].get(tid)
            if nxt is None:
                raise self._illegal(state, tid)
            return GrammarState(_END_OF_TURN) if nxt == _ACTION_END else GrammarState(_ACTION, node=nxt)
        if phase in self._fixed:
            if phase == _DONE or tid != self._fixed[phase][0]:
                raise self._illegal(state, tid)
            if phase == _BOX_START:
                return GrammarState(_OPEN1)
            if phase == _OPEN1:
                return GrammarState(_X1)
            if phase == _MID_COMMA:
                return state._replace(phase=_OPEN2)
            if phase == _OPEN2:
                return state._replace(phase=_X2)
            if phase == _BOX_END:
                return GrammarState(_ACT_START)
            if phase == _ACT_START:
                return GrammarState(_ACTION, node=self._trie.roots[0])
            return GrammarState(_DONE)  # _END_OF_TURN
        lo, hi, term = self._number_bounds(state)
        bits = _number_bits(state.prefix, lo, hi)
        digit = self._digit_of.get(tid)
        if digit is not None and bits >> digit & 1:
            return state._replace(prefix=digit if state.prefix < 0 else state.prefix * 10 + digit)
        if tid != term or not bits & _TERMINATOR_BIT:
            raise self._illegal(state, tid)
        if phase == _X1:
            return GrammarState(_Y1, x1=state.prefix)
        if phase == _Y1:
            return GrammarState(self._after_y1, x1=state.x1, y1=state.prefix)
        if phase == _X2:
            return GrammarState(_Y2, y1=state.y1)
        return GrammarState(_BOX_END)  # _Y2: the values are no longer needed

    def advance_through(self, state: GrammarState, token_ids: Iterable[int]) -> GrammarState:
        """The state after writing every token of `token_ids` in turn (e.g. a forced run)."""
        for tid in token_ids:
            state = self.advance(state, tid)
        return state

    def forced_run(self, state: GrammarState) -> list[int]:
        """The maximal run of tokens from `state` that are each the only legal token ([] if none).

        The runtime appends them without sampling (one decoder call for the whole run).
        """
        run: list[int] = []
        ids = self.allowed_ids(state)
        while len(ids) == 1:
            tid = int(ids[0])
            run.append(tid)
            state = self.advance(state, tid)
            ids = self.allowed_ids(state)
        return run

    def parse(self, token_ids: Iterable[int]) -> GrammarOutput:
        """Check a whole output against the grammar and read its box and action.

        The final end-of-turn token may be left out. ValueError names the first illegal token or
        says where the output stops short.
        """
        state = self.initial_state()
        numbers: list[int] = []
        action_nodes: dict[int, int] = {}
        action_tokens: list[str] = []
        for position, tid in enumerate(token_ids):
            try:
                nxt = self.advance(state, tid)
            except ValueError as exc:
                raise ValueError(f"output token {position}: {exc}") from None
            if state.phase in _NUMBER_PHASES and nxt.phase != state.phase:
                numbers.append(state.prefix)
            if nxt.phase in (_ACTION, _END_OF_TURN) and state.phase in (_ACT_START, _ACTION):
                action_tokens.append(self._action_text[int(tid)])
                if nxt.phase == _ACTION:
                    action_nodes[self._trie.axis_of[nxt.node]] = nxt.node
            state = nxt
        if state.phase not in (_END_OF_TURN, _DONE):
            raise ValueError(f"output is incomplete: it stops {_where(state)} (expected a box, an "
                             f"action and {self.end_of_turn!r})")
        values = []
        for i, axis in enumerate(AXES):
            node = action_nodes.get(i)
            values.append(self.vocabulary.from_quanta(axis, self._trie.value_of[node] or 0)
                          if node is not None else 0.0)
        action = Action(*values)
        x1, y1, x2, y2 = numbers
        return GrammarOutput((x1, y1, x2, y2), action, tuple(action_tokens))

    # ------------------------------------------------------------------ helpers for callers
    @property
    def all_ids(self) -> np.ndarray:
        """Every token id the grammar can ever allow (sorted): the only logits rows worth computing."""
        return self._all_ids

    def logits_mask_fn(self, vocab_size: int) -> Callable[[Iterable[int]], np.ndarray]:
        """A function (generated token ids so far) -> bool mask of `vocab_size`, for a logits processor.

        Pass only the tokens generated after the prompt. Consecutive calls that extend the previous
        prefix advance incrementally. Once the output is done the mask allows only the end-of-turn
        token (so padded batch rows keep a finite logit). Wrap it in export/tests, e.g.
        `scores[~torch.from_numpy(fn(ids))] = -inf`. Each call returns a new array.
        """
        if vocab_size <= self._all_ids[-1]:
            raise ValueError(f"vocab_size {vocab_size} is too small: the grammar uses token id "
                             f"{int(self._all_ids[-1])}")
        memo: dict[str, object] = {"ids": [], "state": self.initial_state()}

        def mask_for(prefix_ids: Iterable[int]) -> np.ndarray:
            ids = [int(t) for t in prefix_ids]
            seen: list[int] = memo["ids"]  # type: ignore[assignment]
            if ids[:len(seen)] == seen:
                state, start = memo["state"], len(seen)
            else:
                state, start = self.initial_state(), 0
            for tid in ids[start:]:
                state = self.advance(state, tid)  # type: ignore[arg-type]
            memo["ids"], memo["state"] = ids, state
            if self.is_done(state):  # type: ignore[arg-type]
                out = np.zeros(vocab_size, dtype=bool)
                out[self._eot_id] = True
                return out
            return self.mask(state, vocab_size)  # type: ignore[arg-type]

        return mask_for

    # ------------------------------------------------------------------ internals
    def _number_bounds(self, state: GrammarState) -> tuple[int, int, int]:
        """(lo, hi, terminator id) of the number being written."""
        phase = state.phase
        if phase == _X1:
            return 0, self.image_width - 1, self._comma_id
        if phase == _Y1:
            return 0, self.image_height - 1, self._y1_end_id
        if phase == _X2:
            return state.x1 + 1, self.image_width, self._comma_id
        return state.y1 + 1, self.image_height, self._close_id

    def _number_ids_for(self, bits: int, term: int) -> np.ndarray:
        key = (bits, term)
        ids = self._number_ids.get(key)
        if ids is None:
            chosen = [self._digit_ids[d] for d in range(10) if bits >> d & 1]
            if bits & _TERMINATOR_BIT:
                chosen.append(term)
            ids = self._number_ids[key] = _frozen(sorted(chosen))
        return ids

    def _action_step(self, node: int) -> tuple[np.ndarray, dict[int, int]]:
        """(allowed ids, token id -> next node or _ACTION_END) from an action trie node, under the limits."""
        step = self._action_steps.get(node)
        if step is not None:
            return step
        trie = self._trie
        axis = trie.axis_of[node]
        nxt = {tid: child for tid, child in trie.children[node].items() if self._feasible(child)}
        value = trie.value_of[node]
        lo, hi = self._bounds_q[axis]
        if value is not None and lo <= value <= hi:  # this axis may stop here
            for later in range(axis + 1, len(AXES)):
                root = trie.roots[later]
                nxt.update((tid, child) for tid, child in trie.children[root].items()
                           if self._feasible(child))
                if not self._zero_ok[later]:  # that axis must write something: nothing beyond it yet
                    break
            else:
                nxt[self._act_end_id] = _ACTION_END
        step = self._action_steps[node] = (_frozen(sorted(nxt)), nxt)
        return step

    def _feasible(self, node: int) -> bool:
        """Whether some value written through `node` lies inside its axis's limits."""
        values = self._trie.values_below[node]
        lo, hi = self._bounds_q[self._trie.axis_of[node]]
        return bisect_left(values, lo) < bisect_right(values, hi)

    def _illegal(self, state: GrammarState, tid: int) -> ValueError:
        names = {v: k for k, v in self._token_to_id.items()} if state.phase != _DONE else {}
        allowed = [names.get(int(i), int(i)) for i in self.allowed_ids(state)]
        shown = allowed if len(allowed) <= 12 else [*allowed[:12], "..."]
        text = names.get(tid) if names else None
        token = f"token id {tid}" + (f" ({text!r})" if text is not None else "")
        if state.phase == _DONE:
            return ValueError(f"{token} after the end of turn: the output is already complete")
        return ValueError(f"{token} is not allowed {_where(state)}; allowed here: {shown}")


def corner_separator_tokens(tokenize: Callable[[str], Sequence[str]]) -> tuple[str, ...]:
    """How a tokenizer writes the "),(" between the box corners: its tokens for it inside a box.

    `tokenize(text) -> token strings` (e.g. `lambda t: tokenizer.encode(t, add_special_tokens=False)
    .tokens`). Qwen's byte-level BPE writes "),(" as one token; the grammar must offer that token,
    the one the model learned, not ")" "," "(". Falls back to one token a character when the
    tokenizer's split does not isolate the separator between the digits.
    """
    tokens = list(tokenize("(1,2),(3,4)"))
    try:
        start, end = tokens.index("2") + 1, tokens.index("3")
    except ValueError:
        return CLOSE, COMMA, OPEN
    separator = tuple(tokens[start:end])
    return separator if "".join(separator) == CORNER_SEPARATOR else (CLOSE, COMMA, OPEN)


def _where(state: GrammarState) -> str:
    """Where in the output a state is, for error messages."""
    if state.phase in _NUMBER_PHASES:
        so_far = str(state.prefix) if state.prefix >= 0 else "none"
        return f"in {_PHASE_NAMES[state.phase]} (digits so far: {so_far})"
    return f"after {_PHASE_NAMES[state.phase]}"


def _frozen(ids: list[int]) -> np.ndarray:
    arr = np.asarray(ids, dtype=np.int64)
    arr.setflags(write=False)
    return arr
