"""The prompt's fixed head (system prompt through <|vision_start|>) is computed once and reused: the
same tokens as recomputing it every decision, for fp32 and int8 bundles alike, with fewer positions
prefilled per decision."""

from __future__ import annotations

import numpy as np
import pytest

from edge.inference.reference import REFERENCE_CAMERA_SPEC, reference_bundle_dir
from edge.inference.runtime import Runtime
from edge.sim.episodes import EpisodeSettings, make_episodes


@pytest.fixture(scope="module")
def frames():
    episodes = list(make_episodes(0, 8, EpisodeSettings.from_spec(REFERENCE_CAMERA_SPEC)))
    return [(e.start_frame(), e.instruction) for e in episodes]


@pytest.mark.parametrize("which", ["reference", "tiny fp32", "tiny int8"])
def test_the_cached_head_gives_the_same_decisions(which, frames, tiny_bundle_fp32, tiny_bundle_int8):
    bundle = {"reference": reference_bundle_dir(), "tiny fp32": tiny_bundle_fp32,
              "tiny int8": tiny_bundle_int8}[which]
    cached = Runtime.load(bundle, threads=1, prompt_cache=True)
    fresh = Runtime.load(bundle, threads=1, prompt_cache=False)
    for frame, instruction in frames:
        a, b = cached.decide(frame, instruction), fresh.decide(frame, instruction)
        assert a.tokens == b.tokens and a.bbox == b.bbox and a.action == b.action
    head_ids, prefix = cached._head_cache
    assert fresh._head_cache is None
    pad = cached.bundle.prompt.token_ids["image_pad"]
    ids = cached.prompt_ids("Look at the clock.")
    assert prefix.length == len(head_ids) == int(np.argmax(ids == pad)) > 5  # system prompt + user turn
    assert head_ids[-1] == cached.bundle.prompt.token_ids["vision_start"]


def test_a_decision_prefills_only_the_positions_after_the_head(frames):
    rt = Runtime.load(reference_bundle_dir(), threads=1)
    frame, instruction = frames[0]
    rt.decide(frame, instruction)  # builds the cache
    head = rt._head_cache[1].length
    calls = rt.decoder_calls_total
    d = rt.decide(frame, instruction)
    assert rt.decoder_calls_total - calls == d.decoder_calls  # no head call once it is cached
    assert d.prompt_tokens > head
