"""On-device inference: camera frame + instruction -> `Decision`, over a verified ONNX bundle.

    rt = Runtime.load("bundle/", threads=2)             # verifies the manifest, opens the sessions
    d = rt.decide(frame_bgr, "What is the brand of the pen?",
                  limits=ActionLimits(pan=(-10, 25)))     # the mount's reachable intervals, relative
    d.bbox, d.action, d.timings.total_ms

One decision: preprocess (resize to the bundle's model input, patchify, prompt, 3-D rope ids) ->
vision.onnx -> image features scattered into the prompt embeddings -> prefill -> KV-cache decode under
the output grammar (`edge.inference.generate`) -> bbox rescaled to the camera frame + the action. The action
comes from the model's action tokens (`action_source="model"`), from the model's bbox through the
camera geometry (`"geometry"`), or both, compared (`"check"`).

Device side: onnxruntime, numpy, tokenizers; never torch.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edge.actions import AXES, Action
from edge.inference import cpu
from edge.inference.bundle import Bundle
from edge.inference.cpu import weight_format_advice, weight_format_speed
from edge.inference.generate import (
    DecoderRunner,
    EmbedRunner,
    GenerationResult,
    PrefixKV,
    Sampling,
    generate,
    kv_device,
)
from edge.inference.grammar import ActionLimits, OutputGrammar, corner_separator_tokens
from edge.inference.preprocess import PreparedImage, build_prompt_ids, prepare_image, rope_position_ids
from edge.inference.providers import (
    ALIASES_BY_NAME,
    ProviderError,
    check_available,
    check_target,
    log_fields,
    open_session,
    parse_providers,
    with_tensorrt_options,
)
from edge.inference.threads import AUTO as AUTO_THREADS
from edge.inference.threads import auto_threads
from edge.inference.tokenizer import BundleTokenizer

ACTION_SOURCES = ("model", "geometry", "check")
MAX_NEW_TOKENS = 128  # the grammar's longest output is ~60 tokens


@dataclass(frozen=True)
class CheckTolerance:
    """How far the model's action may be from the geometric one before `check` flags it (per axis:
    degrees, degrees, zoom units). Defaults: about the paper's MAE (2.04°, 1.68°, 65 units), rounded up."""

    pan_deg: float = 2.5
    tilt_deg: float = 2.5
    zoom_units: float = 70.0

    def __post_init__(self) -> None:
        for name in ("pan_deg", "tilt_deg", "zoom_units"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"CheckTolerance.{name} = {v} must be a finite number >= 0")

    def exceeded(self, delta: Action) -> list[str]:
        """The axes of `delta` (model minus geometry) beyond the tolerance."""
        return [axis for axis, tol in zip(AXES, (self.pan_deg, self.tilt_deg, self.zoom_units), strict=True)
                if abs(delta.value(axis)) > tol + 1e-9]


@dataclass(frozen=True)
class Timings:
    """Where one decision's time went, in milliseconds."""

    preprocess_ms: float
    vision_ms: float
    prefill_ms: float
    decode_ms: float
    total_ms: float

    def as_dict(self) -> dict[str, float]:
        return {k: round(v, 3) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class Decision:
    """The outcome of one decision.

    `bbox`: the target box in CAMERA-FRAME pixels (x1, y1, x2, y2); `bbox_model` the same as the model
    wrote it, in pixels of the model input (`input_size`). `action`: what to execute (pan/tilt degrees,
    zoom units; from `action_source`). `model_action` / `geometry_action` as computed (the geometric one
    only with a camera model); `action_delta` = model - geometry and `disagreement` (axes beyond the
    tolerance) in `check` mode. `tokens`/`text`: the raw output. `decoder_calls`: ORT decoder runs.
    """

    bbox: tuple[float, float, float, float]
    bbox_model: tuple[int, int, int, int]
    action: Action
    action_source: str
    model_action: Action
    geometry_action: Action | None
    action_delta: Action | None
    disagreement: tuple[str, ...]
    tokens: tuple[int, ...]
    text: str
    decoder_calls: int
    sampled_tokens: int
    forced_tokens: int
    prompt_tokens: int
    frame_size: tuple[int, int]
    input_size: tuple[int, int]
    resized: bool
    timings: Timings
    limits: ActionLimits | None = field(default=None)
    # Axes on which the geometry's action was cut to the codec range or the live limits: what it
    # wanted, before the cut (None when nothing was cut or there is no geometric action).
    geometry_wanted: Action | None = field(default=None)
    geometry_clamped: tuple[str, ...] = field(default=())

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (what `eyevla-edge infer --json` prints)."""
        def act(a: Action | None) -> dict[str, float] | None:
            return None if a is None else a.as_dict()

        return {
            "bbox": [round(v, 2) for v in self.bbox], "bbox_model": list(self.bbox_model),
            "action": act(self.action), "action_source": self.action_source,
            "model_action": act(self.model_action), "geometry_action": act(self.geometry_action),
            "action_delta": act(self.action_delta), "disagreement": list(self.disagreement),
            "geometry_clamped": list(self.geometry_clamped), "geometry_wanted": act(self.geometry_wanted),
            "text": self.text, "tokens": list(self.tokens), "decoder_calls": self.decoder_calls,
            "sampled_tokens": self.sampled_tokens, "forced_tokens": self.forced_tokens,
            "prompt_tokens": self.prompt_tokens, "frame_size": list(self.frame_size),
            "input_size": list(self.input_size), "resized": self.resized, "timings": self.timings.as_dict(),
        }


def session_options(threads: int | None = None, inter_threads: int | None = 1, spin: bool = True):
    """onnxruntime SessionOptions: `threads` intra-op threads (None = ORT's default, one per physical
    core), sequential execution, full graph optimisation. `spin=False` stops idle worker threads from
    busy-waiting: use it when other processes share the cores (measured on a busy 2-vCPU host, 2
    threads: int8 decode step 95 ms spinning vs 49 ms not); spinning is faster on a dedicated device."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if not spin:
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
    if threads is not None:
        if threads < 1:
            raise ValueError(f"threads = {threads} must be >= 1 (or None for onnxruntime's default)")
        opts.intra_op_num_threads = int(threads)
    if inter_threads is not None:
        opts.inter_op_num_threads = int(inter_threads)
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return opts


def resolve_providers(providers: Any) -> list:
    """The execution providers to ask onnxruntime for (names or (name, options) entries), parsed
    (`edge.inference.providers` syntax) and checked against this build. None = CPU. Unlike before,
    the CPU is NOT appended: list `cpu` to accept a fallback (see `providers.open_session`)."""
    import onnxruntime as ort

    specs = parse_providers(providers)
    check_available(specs, ort.get_available_providers())
    return [p.entry() for p in specs] or ["CPUExecutionProvider"]


def _device_id(session) -> int:
    """The device id the session's first provider was given (0 when it has none)."""
    providers = session.get_providers()
    options = session.get_provider_options().get(providers[0], {}) if providers else {}
    return int(options.get("device_id", 0) or 0)


class _GrammarHead:
    """lm_head rows for the tokens the grammar can ever allow, fp32 (dequantised once): the masking
    hook computes logits for the currently allowed rows only.

    The gathered rows are cached per allowed set; live limits make new sets as the mount moves, so the
    cache is emptied when it reaches CACHE_ENTRIES (a daemon runs for months; 7B rows are 14 KB each).
    """

    CACHE_ENTRIES = 256

    def __init__(self, lm_head, grammar_ids: np.ndarray):
        self.ids = np.asarray(grammar_ids, dtype=np.int64)
        rows = np.asarray(lm_head.weight[self.ids], dtype=np.float32)
        if lm_head.scale is not None:
            rows = rows * np.asarray(lm_head.scale[self.ids], dtype=np.float32)[:, None]
        self.rows = np.ascontiguousarray(rows)
        self._cache: dict[bytes, np.ndarray] = {}

    def __call__(self, hidden: np.ndarray, allowed: np.ndarray) -> np.ndarray:
        key = allowed.tobytes()
        sub = self._cache.get(key)
        if sub is None:
            if len(self._cache) >= self.CACHE_ENTRIES:
                self._cache.clear()
            sub = self._cache[key] = np.ascontiguousarray(self.rows[np.searchsorted(self.ids, allowed)])
        return sub @ hidden


@dataclass(frozen=True)
class Generated:
    """`Runtime.generate`'s output: the generation, the prompt ids, and the prompt/vision times (ms)."""

    result: GenerationResult
    prompt_ids: np.ndarray
    prompt_ms: float
    vision_ms: float


class Runtime:
    """A loaded bundle, ready to decide. Build with `Runtime.load(bundle_dir, ...)`; not thread-safe
    (one decision at a time: the KV buffers are reused)."""

    def __init__(self, bundle: Bundle, sessions: dict[str, Any], *, forced_runs: bool = True,
                 prompt_cache: bool = True):
        self.bundle = bundle
        self.forced_runs = forced_runs
        self.prompt_cache = prompt_cache  # reuse the prompt head's KV (`_prompt_head`)
        self._head_cache: tuple[np.ndarray, PrefixKV] | None = None
        self._vision, self._embed_session, self._decoder_session = (
            sessions["vision"], sessions["embed"], sessions["decoder"])
        self.tokenizer = BundleTokenizer.from_file(bundle.tokenizer_path)
        self.token_to_id = self.tokenizer.vocabulary()
        self.vocabulary = bundle.vocabulary()
        prompt, pre, text = bundle.prompt, bundle.preprocess, bundle.text
        self._special = self.tokenizer.special_tokens()
        self.grammar = OutputGrammar(self.token_to_id, self.vocabulary, pre.width, pre.height,
                                     box_start=prompt.tokens["box_start"], box_end=prompt.tokens["box_end"],
                                     end_of_turn=prompt.tokens["end_of_turn"],
                                     corner_separator=corner_separator_tokens(self._tokens))
        self._head = _GrammarHead(bundle.lm_head(), self.grammar.all_ids)
        if self._head.rows.shape[1] != text.hidden_size:
            raise ValueError(f"{bundle.path}: lm_head has {self._head.rows.shape[1]} columns but the "
                             f"decoder's hidden size is {text.hidden_size}; rebuild the bundle")
        capacity = pre.n_image_tokens + 512
        self._decoder = DecoderRunner(self._decoder_session, text.num_layers, text.num_kv_heads,
                                      text.head_dim, text.hidden_size, capacity,
                                      kv_device=kv_device(self._decoder_session.get_providers()),
                                      device_id=_device_id(self._decoder_session))
        self._embed = EmbedRunner(self._embed_session, text.hidden_size, capacity)
        vis_in = self._vision.get_inputs()[0]
        self._vision_input = vis_in.name
        want = (pre.n_patches, pre.patch_dim)
        if list(vis_in.shape) != list(want):
            raise ValueError(f"{bundle.vision_path}: takes pixel_values {vis_in.shape}, but preprocess.json "
                             f"says {list(want)}; rebuild the bundle")

    @classmethod
    def load(cls, bundle_dir: str | Path, *, threads: int | None = None, inter_threads: int | None = 1,
             providers: Sequence[str | tuple[str, Mapping[str, Any]]] | None = None, verify: bool = True,
             forced_runs: bool = True, spin: bool = True, prompt_cache: bool = True) -> Runtime:
        """Open and verify a bundle (BundleError names the file at fault) and create its ORT sessions.

        `threads`: intra-op threads per session (0 = auto, `edge.inference.threads`: 1 for small
        decoders, the physical cores for large ones; None = onnxruntime's default); `providers`: `--providers`
        text, a list of entries, or (name, options) pairs (None = CPU; see `edge.inference.providers`:
        no silent CPU fallback, the bundle's target checked); `forced_runs`: append forced tokens in
        one decoder call (on by default; off = one call per token, for comparison); `spin`: let idle
        ORT threads busy-wait (see `session_options`); `verify`: check every sha256; `prompt_cache`:
        compute the prompt's fixed head (system prompt through `<|vision_start|>`) once and start every
        decision after it (off = the whole prompt each time, for comparison).
        """
        import onnxruntime as ort

        specs = parse_providers(providers)
        check_available(specs, ort.get_available_providers())
        bundle = Bundle.load(bundle_dir, verify_hashes=verify)
        check_target(bundle.manifest, specs)
        threads_why = "given" if threads is not None else "onnxruntime's default"
        if threads == AUTO_THREADS:
            threads, threads_why = auto_threads(bundle.path)
        sessions, placement = {}, {}
        for key, path in (("vision", bundle.vision_path), ("embed", bundle.embed_path),
                          ("decoder", bundle.decoder_path)):
            try:
                graph_specs = with_tensorrt_options(specs, bundle.manifest, path.name)  # profiles, fp16
                sessions[key], placed = open_session(
                    path, graph_specs, lambda: session_options(threads, inter_threads, spin), key)
            except ProviderError:
                raise
            except Exception as exc:  # ORT raises its own exception types; name the file
                raise ValueError(f"{path}: onnxruntime cannot load it ({exc}); rebuild the bundle") from exc
            placement[key] = placed.nodes
        rt = cls(bundle, sessions, forced_runs=forced_runs, prompt_cache=prompt_cache)
        rt._placement = placement
        rt.threads, rt.threads_why = threads, threads_why
        log_fields(logging.INFO, "providers", threads=threads, threads_why=threads_why,
                   **provider_fields(rt.providers_in_use))
        level, advice = weight_format_advice(bundle.manifest, cpu.detect())
        rt.format_advice = (level, advice)
        if level != "ok":
            log_fields(logging.WARNING, "weight_format", advice=advice)
        speed = weight_format_speed(bundle.manifest, cpu.detect())
        if speed is not None and rt.providers_in_use["decoder"]["providers"][0] == "CPUExecutionProvider":
            log_fields(logging.WARNING, "weight_format_speed", advice=speed[1])
        return rt

    # ------------------------------------------------------------------ pieces
    @property
    def input_size(self) -> tuple[int, int]:
        """The model input (width, height) in pixels that frames are resized to."""
        return self.bundle.preprocess.width, self.bundle.preprocess.height

    @property
    def providers_in_use(self) -> dict[str, dict[str, Any]]:
        """Per graph: the providers its session holds (most preferred first) and, where they were
        counted, the nodes each runs (-1: all of them, not counted); for the decoder also where its KV
        cache lives ("cpu" or "cuda"). For `/v1/status` and the logs."""
        sessions = {"vision": self._vision, "embed": self._embed_session, "decoder": self._decoder_session}
        placement = getattr(self, "_placement", {})
        used = {k: {"providers": list(s.get_providers()), "nodes": dict(placement.get(k, {}))}
                for k, s in sessions.items()}
        used["decoder"]["kv_cache"] = self._decoder.kv_device  # where the KV arenas live
        return used

    @property
    def decoder_calls_total(self) -> int:
        """Decoder runs since load (all decisions)."""
        return self._decoder.calls

    def _tokens(self, text: str) -> list[str]:
        return self.tokenizer.tokens(text)

    def encode(self, text: str) -> list[int]:
        """Token ids of `text` (special-token strings become their ids; nothing added)."""
        return self.tokenizer.ids(text)

    def prompt_ids(self, instruction: str, n_image_tokens: int | None = None) -> np.ndarray:
        """The chat prompt's ids for one image and `instruction` (ValueError for a bad instruction)."""
        prompt = self.bundle.prompt
        n = self.bundle.preprocess.n_image_tokens if n_image_tokens is None else n_image_tokens
        return build_prompt_ids(self.encode, instruction, n, template=prompt.template,
                                system=prompt.system, image_pad=prompt.tokens["image_pad"],
                                image_pad_id=prompt.token_ids["image_pad"], special_tokens=self._special)

    def prepare(self, frame: np.ndarray, color: str = "bgr") -> PreparedImage:
        """The frame resized to the bundle's model input and patchified (ValueError for a bad frame)."""
        return prepare_image(frame, self.bundle.preprocess, color=color)

    def image_features(self, prepared: PreparedImage) -> np.ndarray:
        """vision.onnx: float32 [n_image_tokens, hidden]."""
        return self._vision.run(None, {self._vision_input: prepared.pixel_values})[0]

    def generate(self, prepared: PreparedImage, instruction: str, *, limits: ActionLimits | None = None,
                 sampling: Sampling | None = None, forced_runs: bool | None = None) -> Generated:
        """Run the model on a prepared image: the output tokens, prompt ids and stage times."""
        t0 = time.perf_counter()
        pad_id = self.bundle.prompt.token_ids["image_pad"]
        ids = self.prompt_ids(instruction, prepared.n_image_tokens)
        positions, delta = rope_position_ids(ids, pad_id, prepared.grid_thw, prepared.merge_size)
        grammar = self.grammar if limits is None else self.grammar.with_limits(limits)
        t1 = time.perf_counter()
        features = self.image_features(prepared)
        if features.shape[0] != prepared.n_image_tokens:
            raise ValueError(f"vision.onnx returned {features.shape[0]} image features for "
                             f"{prepared.n_image_tokens} image tokens; rebuild the bundle")
        t2 = time.perf_counter()
        embeds = np.array(self._embed.run(ids), copy=True)  # the embed buffer is reused below
        embeds[0, ids == pad_id] = features
        prefix = self._prompt_head(ids, embeds, positions)
        result = generate(self._decoder, self._embed, self._head, grammar, embeds, positions, delta,
                          forced_runs=self.forced_runs if forced_runs is None else forced_runs,
                          sampling=sampling or Sampling(), max_new_tokens=MAX_NEW_TOKENS, prefix=prefix)
        return Generated(result, ids, prompt_ms=(t1 - t0) * 1e3, vision_ms=(t2 - t1) * 1e3)

    def _prompt_head(self, ids: np.ndarray, embeds: np.ndarray, positions: np.ndarray) -> PrefixKV | None:
        """The KV of the prompt's fixed head (system prompt through `<|vision_start|>`: the same for
        every instruction and frame), computed on first use and reused by every later decision.

        The prefill is always two decoder calls, the head and then the rest, so a decision is the
        same with the cache as without (`prompt_cache=False` recomputes the head each time): int8's
        activation scale is per call, and one call over both would quantize the image rows by the
        head's (often far larger) activations. Measured on the reference model's int8 bundle (60
        eval episodes vs its fp32 bundle): 22/60 identical token sequences split, 15/60 in one call."""
        if self._decoder.resident:  # device arenas: one prefill call (no host copy to restore from)
            return None
        first_pad = int(np.argmax(ids == self.bundle.prompt.token_ids["image_pad"]))
        head = ids[:first_pad]
        cached = self._head_cache
        if self.prompt_cache and cached is not None and np.array_equal(cached[0], head):
            return cached[1]
        if first_pad == 0:
            return None
        self._decoder.reset()
        self._decoder.ensure_capacity(len(ids) + MAX_NEW_TOKENS)
        feed = np.ascontiguousarray(embeds[:, :first_pad])
        head_positions = self._decoder.positions_buffer(first_pad)
        head_positions[:] = positions[:, None, :first_pad]
        self._decoder.run(feed, head_positions)
        snapshot = self._decoder.snapshot()
        if self.prompt_cache:
            self._head_cache = (head.copy(), snapshot) if snapshot is not None else None
        return snapshot

    # ------------------------------------------------------------------ the decision
    def decide(self, frame_bgr: np.ndarray, instruction: str, *, limits: ActionLimits | None = None,
               action_source: str = "model", camera: Any = None, pose: Any = (0.0, 0.0, 0.0),
               tolerance: CheckTolerance | None = None, sampling: Sampling | None = None,
               forced_runs: bool | None = None, color: str = "bgr") -> Decision:
        """One decision for a camera frame (uint8 BGR by default) and an instruction.

        `limits`: the mount's reachable action intervals (relative degrees / zoom units): the grammar
        lets the model write only actions inside them. `action_source`: "model" (the action tokens),
        "geometry" (the model's bbox through `camera`, an `edge.geometry.CameraModel`, from `pose`, the
        mount's current (pan_deg, tilt_deg, zoom_units)) or "check" (model action, plus the geometric
        one and their difference, flagged beyond `tolerance`, default `CheckTolerance()`). `sampling`:
        greedy unless given. ValueError for a bad frame, instruction,
        source or limits.
        """
        t0 = time.perf_counter()
        if action_source not in ACTION_SOURCES:
            raise ValueError(f"action_source = {action_source!r}; expected one of {ACTION_SOURCES}")
        if action_source != "model" and camera is None:
            raise ValueError(f"action_source {action_source!r} needs camera=CameraModel (the calibration "
                             f"file's camera section); use action_source='model' without one")
        prepared = self.prepare(frame_bgr, color)
        t1 = time.perf_counter()
        gen = self.generate(prepared, instruction, limits=limits, sampling=sampling, forced_runs=forced_runs)
        result = gen.result
        out = self.grammar.parse(result.tokens)
        x1, y1 = prepared.to_frame_xy(out.bbox[0], out.bbox[1])
        x2, y2 = prepared.to_frame_xy(out.bbox[2], out.bbox[3])
        bbox = (x1, y1, x2, y2)
        model_action = out.action
        geo = delta = wanted = None
        flagged: tuple[str, ...] = ()
        clamped: tuple[str, ...] = ()
        if action_source != "model":
            wanted, geo = self._geometric(bbox, camera, prepared.frame_size, pose, limits)
            clamped = clamped_axes(wanted, geo, self.vocabulary)
            wanted = wanted if clamped else None
            delta = Action(*(round(model_action.value(a) - geo.value(a), 6) for a in AXES))
            if action_source == "check":
                flagged = tuple((tolerance or CheckTolerance()).exceeded(delta))
        action = geo if action_source == "geometry" else model_action
        timings = Timings(preprocess_ms=(t1 - t0) * 1e3 + gen.prompt_ms, vision_ms=gen.vision_ms,
                          prefill_ms=result.prefill_ms, decode_ms=result.decode_ms,
                          total_ms=(time.perf_counter() - t0) * 1e3)
        return Decision(bbox=bbox, bbox_model=out.bbox, action=action, action_source=action_source,
                        model_action=model_action, geometry_action=geo, action_delta=delta,
                        disagreement=flagged, tokens=result.tokens,
                        text=self.tokenizer.decode(list(result.tokens)),
                        decoder_calls=result.decoder_calls, sampled_tokens=result.sampled_tokens,
                        forced_tokens=result.forced_tokens, prompt_tokens=len(gen.prompt_ids),
                        frame_size=prepared.frame_size, input_size=prepared.input_size,
                        resized=prepared.resized, timings=timings, limits=limits,
                        geometry_wanted=wanted, geometry_clamped=clamped)

    def geometric_action(self, bbox_frame: Sequence[float], camera: Any, frame_size: tuple[int, int],
                         pose: Any = (0.0, 0.0, 0.0), limits: ActionLimits | None = None) -> Action:
        """The action that centres and magnifies `bbox_frame` (camera-frame pixels) by the camera
        geometry, rounded to the codec's resolution and kept inside the codec range and `limits`."""
        return self._geometric(bbox_frame, camera, frame_size, pose, limits)[1]

    def _geometric(self, bbox_frame: Sequence[float], camera: Any, frame_size: tuple[int, int],
                   pose: Any, limits: ActionLimits | None) -> tuple[Action, Action]:
        """(what the geometry wants, that action fitted into the codec and `limits`)."""
        from edge.geometry import bbox_to_action

        if (camera.width_px, camera.height_px) != tuple(frame_size):
            camera = camera.scaled_to(*frame_size)
        raw = bbox_to_action(bbox_frame, camera, pose)
        return raw, fit_action(raw, self.vocabulary, limits)


def provider_fields(in_use: Mapping[str, Mapping[str, Any]]) -> dict[str, str]:
    """`providers_in_use` as flat log fields: `vision=cpu decoder=cuda,cpu decoder_kv_cache=cuda ...`
    (short provider names, most preferred first; node counts where they were counted)."""
    out: dict[str, str] = {}
    for graph, used in in_use.items():
        out[graph] = ",".join(ALIASES_BY_NAME.get(p, p) for p in used.get("providers", ()))
        nodes = used.get("nodes") or {}
        if nodes:
            out[f"{graph}_nodes"] = ",".join(f"{ALIASES_BY_NAME.get(k, k)}:{v}" for k, v in nodes.items())
        if used.get("kv_cache"):
            out[f"{graph}_kv_cache"] = str(used["kv_cache"])
    return out


def clamped_axes(wanted: Action, fitted: Action, vocabulary) -> tuple[str, ...]:
    """The axes on which `fitted` differs from `wanted` by more than the codec's rounding (half a
    resolution step): those the codec range or the live limits cut."""
    def cut(axis: str) -> bool:
        return abs(wanted.value(axis) - fitted.value(axis)) > vocabulary.axes[axis].resolution / 2 + 1e-9
    return tuple(axis for axis in AXES if cut(axis))


def fit_action(action: Action, vocabulary, limits: ActionLimits | None = None) -> Action:
    """`action` rounded to the codec's resolution and clipped into the codec range and `limits`."""
    bounds = limits if limits is not None else ActionLimits()
    clipped = vocabulary.clamp(action)
    values = []
    for axis in AXES:
        lo, hi = bounds.quanta_interval(vocabulary, axis)
        q = min(max(vocabulary.to_quanta(axis, clipped.value(axis)), lo), hi)
        values.append(vocabulary.from_quanta(axis, q))
    return Action(*values)
