"""The constrained KV-cache decode loop over the bundle's ONNX decoder.

One decision is: prefill the prompt (plus the forced tokens that open the output) in one decoder call,
then repeat: logits for the tokens the grammar allows -> pick one -> feed it, together with the forced
run that follows it, in ONE decoder call (k new positions). So the decoder is called at most
(sampled tokens + 1) times; with forced runs off it is called once per output token, like `generate()`.

Buffers are allocated once and reused: the KV cache lives in two flat arenas per layer tensor that the
decoder reads from and writes into alternately (ORT I/O binding, no per-token allocation or copy of
the cache on our side), and the attention mask, position ids, embeddings and hidden state have fixed
homes too. The decoder returns the last position's hidden state only; logits are computed for the
grammar's rows of `lm_head` alone (a few dozen of ~152k).

On an accelerator (`kv_device`: the decoder session's first provider is CUDA or TensorRT) the arenas
are device memory (`OrtValue`s): the cache never crosses the bus; per call only the new positions'
embeddings, mask and position ids go in and one hidden state (hidden_size floats) comes back.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from edge.inference.grammar import OutputGrammar

# Providers whose sessions read and write device memory: the KV arenas then live there.
DEVICE_OF_PROVIDER = {"CUDAExecutionProvider": "cuda", "TensorrtExecutionProvider": "cuda",
                      "NvTensorRTRTXExecutionProvider": "cuda"}


def kv_device(providers: Sequence[str]) -> str:
    """Where a decoder session with these providers (most preferred first) wants its KV cache."""
    return DEVICE_OF_PROVIDER.get(providers[0], "cpu") if providers else "cpu"


def _bind(binding, name: str, array: np.ndarray, output: bool = False) -> None:
    """Bind a C-contiguous numpy array (input or output) to an ORT I/O binding without copying."""
    if not array.flags.c_contiguous:
        raise ValueError(f"{name}: the buffer must be C-contiguous")
    bind = binding.bind_output if output else binding.bind_input
    bind(name, "cpu", 0, array.dtype.type, list(array.shape), array.ctypes.data)


class _DeviceArenas:
    """The KV arenas as `OrtValue`s on `device` ([side][layer tensor], each `per` float32s): a
    tensor's first `kv_heads * length * head_dim` elements are bound with their [1, H, L, D] shape."""

    def __init__(self, n_tensors: int, per: int, device: str, device_id: int):
        import onnxruntime as ort

        self.device, self.device_id = device, device_id
        self.values = [[ort.OrtValue.ortvalue_from_shape_and_type([per], np.float32, device, device_id)
                        for _ in range(n_tensors)] for _side in range(2)]

    def bind(self, binding, name: str, side: int, tensor: int, shape: list[int], output: bool) -> None:
        bind = binding.bind_output if output else binding.bind_input
        bind(name, self.device, self.device_id, np.float32, shape, self.values[side][tensor].data_ptr())


@dataclass(frozen=True)
class PrefixKV:
    """The KV cache of a prompt's first `length` positions (every layer tensor, flat [tensors, n])."""

    length: int
    kv: np.ndarray


class DecoderRunner:
    """decoder.onnx with its KV cache held in reused buffers (batch 1).

    `run(embeds [1, k, hidden], positions [3, 1, k])` appends k positions and returns the last
    position's hidden state (a view into a reused buffer: copy it to keep it). `reset()` empties the
    cache. The arenas grow (once) when a decision needs more than `capacity` positions.
    """

    def __init__(self, session, n_layers: int, kv_heads: int, head_dim: int, hidden_size: int,
                 capacity: int = 512, kv_device: str = "cpu", device_id: int = 0,
                 resident: bool | None = None):
        """`kv_device`: "cpu" or an accelerator ("cuda") the arenas live on; `resident` (default: off
        the CPU) makes them `OrtValue`s even on the CPU, the device code path without a device."""
        self.session = session
        self.kv_device, self.device_id = kv_device, device_id
        self.resident = kv_device != "cpu" if resident is None else resident
        self.n_layers, self.kv_heads, self.head_dim = n_layers, kv_heads, head_dim
        self.hidden_size = hidden_size
        self.past_names = [f"past_key_values.{i}.{kv}" for i in range(n_layers) for kv in ("key", "value")]
        self.present_names = [f"present.{i}.{kv}" for i in range(n_layers) for kv in ("key", "value")]
        names = {i.name for i in session.get_inputs()} | {o.name for o in session.get_outputs()}
        missing = sorted({"inputs_embeds", "attention_mask", "position_ids", "hidden_states",
                          *self.past_names, *self.present_names} - names)
        if missing:
            raise ValueError(f"decoder.onnx lacks the inputs/outputs {missing[:4]}...; the bundle's decoder "
                             f"does not match its manifest (n_layers={n_layers}); rebuild the bundle")
        self._binding = session.io_binding()
        self._hidden = np.zeros((1, 1, hidden_size), dtype=np.float32)
        self.capacity = 0
        self.length = 0
        self._side = 0
        self.calls = 0
        self.ensure_capacity(capacity)

    def ensure_capacity(self, positions: int) -> None:
        """Make room for `positions` cached positions (reallocates only when growing; empties the cache)."""
        if positions <= self.capacity:
            return
        per = self.kv_heads * positions * self.head_dim
        # [side, layer tensor, flat]: the decoder reads side s and writes side 1 - s.
        if self.resident:
            self._device = _DeviceArenas(2 * self.n_layers, per, self.kv_device, self.device_id)
        else:
            self._arena = np.zeros((2, 2 * self.n_layers, per), dtype=np.float32)
            # np.zeros maps untouched pages: write them now, or the first decode call of a 7B model
            # pays ~100 ms of page faults writing its presents
            self._arena.fill(0.0)
        self._mask = np.ones((1, positions), dtype=np.int64)
        self._positions = np.zeros(3 * positions, dtype=np.int64)
        self.capacity = positions
        self.reset()

    def reset(self) -> None:
        """Forget the cached positions (the next `run` is a prefill)."""
        self.length = 0
        self._side = 0

    def snapshot(self) -> PrefixKV | None:
        """A copy of the cached positions, for `restore` (None for device-resident arenas)."""
        if self.resident:
            return None
        n = self.kv_heads * self.length * self.head_dim
        return PrefixKV(self.length, self._arena[self._side, :, :n].copy())

    def restore(self, prefix: PrefixKV) -> None:
        """Start from `prefix`'s cached positions (instead of an empty cache)."""
        if prefix.length > self.capacity:
            raise ValueError(f"a {prefix.length}-position prefix exceeds the KV capacity {self.capacity}")
        self._arena[0, :, :prefix.kv.shape[1]] = prefix.kv
        self._side, self.length = 0, prefix.length

    def _kv(self, side: int, tensor: int, length: int) -> np.ndarray:
        return self._arena[side, tensor, :self.kv_heads * length * self.head_dim].reshape(
            1, self.kv_heads, length, self.head_dim)

    def positions_buffer(self, k: int) -> np.ndarray:
        """A reused int64 [3, 1, k] buffer to write the next call's position ids into."""
        return self._positions[:3 * k].reshape(3, 1, k)

    def run(self, embeds: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Feed k new positions; returns the hidden state [hidden] of the last one."""
        k = embeds.shape[1]
        past, total = self.length, self.length + k
        if embeds.shape != (1, k, self.hidden_size) or positions.shape != (3, 1, k):
            raise ValueError(f"decoder input shapes {embeds.shape} / {positions.shape} do not match "
                             f"[1, {k}, {self.hidden_size}] / [3, 1, {k}]")
        if total > self.capacity:
            raise ValueError(f"{total} positions exceed the KV cache capacity {self.capacity}")
        b, side = self._binding, self._side
        _bind(b, "inputs_embeds", embeds)
        _bind(b, "attention_mask", self._mask[:, :total])
        _bind(b, "position_ids", positions)
        _bind(b, "hidden_states", self._hidden, output=True)
        if self.resident:
            past_shape = [1, self.kv_heads, past, self.head_dim]
            present_shape = [1, self.kv_heads, total, self.head_dim]
            for j, (past_name, present_name) in enumerate(zip(self.past_names, self.present_names,
                                                              strict=True)):
                self._device.bind(b, past_name, side, j, past_shape, output=False)
                self._device.bind(b, present_name, 1 - side, j, present_shape, output=True)
        else:
            for j, name in enumerate(self.past_names):
                _bind(b, name, self._kv(side, j, past))
            for j, name in enumerate(self.present_names):
                _bind(b, name, self._kv(1 - side, j, total), output=True)
        self.session.run_with_iobinding(b)
        self._side, self.length = 1 - side, total
        self.calls += 1
        return self._hidden[0, 0]


class EmbedRunner:
    """embed.onnx writing into a reused buffer: `run(ids)` -> view [1, len(ids), hidden]."""

    def __init__(self, session, hidden_size: int, capacity: int = 512):
        self.session = session
        self.hidden_size = hidden_size
        self._binding = session.io_binding()
        self.capacity = 0
        self.ensure_capacity(capacity)

    def ensure_capacity(self, tokens: int) -> None:
        if tokens > self.capacity:
            self._ids = np.zeros(tokens, dtype=np.int64)
            self._out = np.zeros(tokens * self.hidden_size, dtype=np.float32)
            self.capacity = tokens

    def run(self, ids: Sequence[int] | np.ndarray) -> np.ndarray:
        k = len(ids)
        self.ensure_capacity(k)
        id_view = self._ids[:k].reshape(1, k)
        id_view[0] = ids
        out = self._out[:k * self.hidden_size].reshape(1, k, self.hidden_size)
        _bind(self._binding, "input_ids", id_view)
        _bind(self._binding, "inputs_embeds", out, output=True)
        self.session.run_with_iobinding(self._binding)
        return out


@dataclass(frozen=True)
class Sampling:
    """How a token is picked among the allowed ones: greedy (temperature 0, the default) or sampled
    with `temperature` and nucleus `top_p` from a generator seeded with `seed`."""

    temperature: float = 0.0
    top_p: float = 1.0
    seed: int | None = None

    def __post_init__(self) -> None:
        if not (self.temperature >= 0.0 and np.isfinite(self.temperature)):
            raise ValueError(f"temperature = {self.temperature} must be a finite number >= 0 (0 = greedy)")
        if not 0.0 < self.top_p <= 1.0:
            raise ValueError(f"top_p = {self.top_p} must lie in (0, 1]")

    @property
    def greedy(self) -> bool:
        return self.temperature == 0.0


def pick(logits: np.ndarray, sampling: Sampling, rng: np.random.Generator | None) -> int:
    """Index into `logits` of the chosen token (greedy: the first maximum, as torch.argmax)."""
    if sampling.greedy or rng is None or len(logits) == 1:
        return int(np.argmax(logits))
    z = logits.astype(np.float64) / sampling.temperature
    p = np.exp(z - z.max())
    p /= p.sum()
    if sampling.top_p < 1.0:
        order = np.argsort(-p, kind="stable")
        keep = np.cumsum(p[order]) - p[order] < sampling.top_p  # always keeps the most likely one
        mask = np.zeros_like(p, dtype=bool)
        mask[order[keep]] = True
        p = np.where(mask, p, 0.0)
        p /= p.sum()
    return int(rng.choice(len(p), p=p))


@dataclass(frozen=True)
class GenerationResult:
    """The output tokens and how they were made. Times in milliseconds."""

    tokens: tuple[int, ...]
    decoder_calls: int
    sampled_tokens: int  # picked from logits (including single-choice tokens when forced runs are off)
    forced_tokens: int  # appended without logits
    prefill_ms: float
    decode_ms: float
    prefill_positions: int


LogitsHook = Callable[[np.ndarray, np.ndarray], np.ndarray]


def generate(decoder: DecoderRunner, embed: EmbedRunner, logits_for: LogitsHook, grammar: OutputGrammar,
             prompt_embeds: np.ndarray, prompt_positions: np.ndarray, rope_delta: int, *,
             forced_runs: bool = True, sampling: Sampling | None = None, max_new_tokens: int = 128,
             prefix: PrefixKV | None = None) -> GenerationResult:
    """Constrained decoding of one output after a prompt.

    `prompt_embeds` float32 [1, L, hidden] (image features already scattered in), `prompt_positions`
    int64 [3, L] and `rope_delta` from `edge.inference.preprocess.rope_position_ids`.
    `logits_for(hidden, ids)` returns the logits of the token ids `ids` (the masking hook: only allowed
    rows are computed). `prefix`: the KV of the prompt's first `prefix.length` positions, computed
    before (the fixed head every prompt shares): the prefill then feeds only the positions after it.
    """
    sampling = sampling or Sampling()
    rng = None if sampling.greedy else np.random.default_rng(sampling.seed)
    L = prompt_embeds.shape[1]
    state = grammar.initial_state()
    tokens: list[int] = []
    sampled = forced = 0

    # Prefill: the prompt, plus the forced tokens that open the output (e.g. "<|box_start|>(").
    opening = grammar.forced_run(state) if forced_runs else []
    for tid in opening:
        state = grammar.advance(state, tid)
    tokens += opening
    forced += len(opening)
    total = L + len(opening)
    decoder.reset()
    decoder.ensure_capacity(total + max_new_tokens)
    embed.ensure_capacity(total + max_new_tokens)
    h = 0
    if prefix is not None:
        decoder.restore(prefix)
        h = prefix.length
    feed = np.empty((1, total - h, prompt_embeds.shape[2]), dtype=np.float32)
    feed[:, :L - h] = prompt_embeds[:, h:]
    if opening:
        feed[:, L - h:] = embed.run(opening)
    positions = decoder.positions_buffer(total - h)
    positions[:, 0, :L - h] = prompt_positions[:, h:]
    positions[:, 0, L - h:] = np.arange(L, total) + rope_delta
    t0 = time.perf_counter()
    hidden = decoder.run(feed, positions)
    t1 = time.perf_counter()
    calls = 1

    while not grammar.is_done(state):
        allowed = grammar.allowed_ids(state)
        if len(allowed) == 0:
            raise RuntimeError("the grammar allows no token here; this is a grammar bug")
        tid = int(allowed[pick(logits_for(hidden, allowed), sampling, rng)])
        state = grammar.advance(state, tid)
        new = [tid]
        sampled += 1
        if forced_runs:
            run = grammar.forced_run(state)
            for forced_id in run:
                state = grammar.advance(state, forced_id)
            new += run
            forced += len(run)
        tokens += new
        if grammar.is_done(state):
            break  # the last tokens need no decoder call: nothing follows them
        if len(tokens) > max_new_tokens:
            raise RuntimeError(f"the output did not finish within {max_new_tokens} tokens")
        k = len(new)
        positions = decoder.positions_buffer(k)
        positions[:] = np.arange(decoder.length, decoder.length + k) + rope_delta
        hidden = decoder.run(embed.run(new), positions)
        calls += 1
    t2 = time.perf_counter()
    return GenerationResult(tuple(tokens), calls, sampled, forced, (t1 - t0) * 1e3, (t2 - t1) * 1e3, total)
