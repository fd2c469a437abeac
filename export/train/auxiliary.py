"""Auxiliary training losses for the reference EyeVLA: what teaches a small model to ground.

REFERENCE-MODEL-NOTES.md found the answer loss alone does not ground: the language model must pick the
image token whose object the instruction names and turn that token's *position* into digits, and
Qwen2.5-VL gives image features no absolute position (the vision tower's 2-D RoPE and the LM's M-RoPE
are both relative). Each loss here supervises one link of that chain; the heads are training-only (kept
in the resume state, never in the checkpoint), so the exported model is plain Qwen2.5-VL.

- `pointer`: at `<|box_start|>` a side head scores the image tokens against the final hidden state and
  is trained to pick the target's centre token.
- `dense` (the default), on the LM's own computation, around its layer `k` (of L):
  * *vision*: every merged image token, as the vision tower hands it to the LM, is classified as
    background or one of the scene labels, and an object's token gives the object's box edges relative
    to its own centre, in tokens (local, so the tower can see it);
  * *position*: the image tokens' hidden state entering layer k gives their grid row and column, as
    classes and as a linear code (the LM can learn it in layers 0..k-1 from the M-RoPE offset to
    `<|vision_start|>`), and the absolute box of the object they lie on (= position + offset);
  * *attention*: one head of layer k, at every answer position, puts its attention mass on the
    target's tokens (the retrieval itself, not a side head);
  * *answer box*: the hidden state leaving layer k, at those positions, gives the target's box, so the
    retrieved box reaches the layers that write the digits;
  * *answer size* (only with a size weight > 0, `--size-weight`): the same prediction's log width and
    log height against the target's. The edge term above is absolute, so a small target's box can be
    a third too large at a cost of a pixel an edge; the zoom is set by the box's relative size (and,
    for a near-square target, by which side is the longer), so this term weighs that directly.
- `dense+query`: `dense`, plus the *query* (the answer positions entering layer k name the target's
  label, read from the instruction), the vision tokens' box *offsets* from their own centre, a linear
  *grid* code, and the attention part weighted 2. Measured no better in its first 27 minutes
  (docs/reference-model.md); kept so that run can be repeated.

A recorded look (`export.train.recorded`, `Sample.dense` False) has only its target's box: its token
classes and query label are IGNORE, and `dense_losses` counts only the parts that box gives.
"""

from __future__ import annotations

from typing import Any

AUX_LOSSES = ("none", "pointer", "dense", "dense+query")
ATTENTION_HEAD = 0  # the supervised head of layer k
ATTENTION_WEIGHT = {"dense": 1.0, "dense+query": 2.0}
SIZE_FLOOR = 1e-3  # answer_size: the smallest side (a share of the input) whose log is taken
SIZE_BETA = 0.1  # answer_size: smooth-L1's quadratic zone, in log units (about 10% of a side)


def _torch():
    import torch

    return torch


def aux_heads(aux: str, hidden: int, n_labels: int, grid: tuple[int, int]):
    """The training-only heads of `aux` (None for "none")."""
    nn = _torch().nn
    if aux == "none":
        return None
    if aux == "pointer":
        return nn.ModuleDict({"q": nn.Linear(hidden, 64), "k": nn.Linear(hidden, 64)})
    rows, cols = grid
    classes = n_labels + 1  # background + the labels
    heads = nn.ModuleDict({"vision": nn.Linear(hidden, classes), "label": nn.Linear(hidden, classes),
                           "row": nn.Linear(hidden, rows), "col": nn.Linear(hidden, cols),
                           "box": nn.Linear(hidden, 4), "answer_box": nn.Linear(hidden, 4)})
    if aux == "dense+query":
        heads.update({"query": nn.Linear(hidden, classes), "offset": nn.Linear(hidden, 4),
                      "grid": nn.Linear(hidden, 2)})
    return heads


def retrieval_layer(num_layers: int) -> int:
    """k: the LM layer whose head is supervised: the middle one (2 of 4), leaving layers after it to
    write the digits and layers before it to build positions and read the instruction."""
    return max(1, num_layers // 2)


class LayerTap:
    """Forward hooks that keep, for one forward pass, the hidden state entering the LM's layer k, the
    state leaving it and its attention weights (eager attention: the weights are returned)."""

    def __init__(self, model, k: int):
        layers = model.model.language_model.layers
        self.k = k
        self.seen: dict[str, Any] = {}

        def before(_module, args, kwargs):
            self.seen["in"] = args[0] if args else kwargs["hidden_states"]

        def after(_module, _args, output):
            self.seen["out"] = output[0] if isinstance(output, tuple) else output

        def attention(_module, _args, output):
            self.seen["attn"] = output[1]

        self._handles = [layers[k].register_forward_pre_hook(before, with_kwargs=True),
                         layers[k].register_forward_hook(after),
                         layers[k].self_attn.register_forward_hook(attention)]
        model.set_attn_implementation("eager")  # sdpa returns no weights

    def first(self, model) -> None:
        """Hooks the LM's first layer input too (the vision tower's merged tokens, as the LM sees them)."""
        def embeds(_module, args, kwargs):
            self.seen["embeds"] = args[0] if args else kwargs["hidden_states"]

        self._handles.append(model.model.language_model.layers[0].register_forward_pre_hook(
            embeds, with_kwargs=True))

    def remove(self) -> None:
        for h in self._handles:
            h.remove()


def pointer_loss(head, hidden, batch: dict[str, Any], image_mask) -> Any:
    """Cross-entropy of the side head's choice at `<|box_start|>` against the target's centre token."""
    torch = _torch()
    F = torch.nn.functional
    rows = torch.arange(hidden.shape[0], device=hidden.device)
    query = head["q"](hidden[rows, batch["box_start"]])  # [B, 64]
    keys = head["k"](hidden[image_mask].view(hidden.shape[0], -1, hidden.shape[-1]))
    scores = torch.einsum("bd,bnd->bn", query, keys) / 8.0
    return F.cross_entropy(scores.float(), batch["pointer"])


def _cross_entropy(logits, targets) -> Any:
    """Cross-entropy over the targets that are not IGNORE (-100); 0 (with a gradient path) when none is."""
    F = _torch().nn.functional
    if not bool((targets != -100).any()):
        return logits.sum() * 0.0
    return F.cross_entropy(logits.float(), targets)


def answer_size_loss(predicted, target, floor: float = SIZE_FLOOR) -> Any:
    """Smooth-L1 of the log width and log height of `predicted` boxes against `target`'s ([M, 4]: x1, y1,
    x2, y2 as shares of the input); a side is floored at `floor` (a share) before its log."""
    torch = _torch()

    def log_size(boxes):
        return torch.log(torch.clamp(boxes[:, 2:] - boxes[:, :2], min=floor))

    return torch.nn.functional.smooth_l1_loss(log_size(predicted.float()), log_size(target.float()),
                                              beta=SIZE_BETA)


def dense_losses(heads, seen: dict[str, Any], batch: dict[str, Any], image_mask,
                 attention_weight: float = 1.0, size_weight: float = 0.0) -> dict[str, Any]:
    """The dense parts (see the module doc), each a scalar; `seen` is a `LayerTap`'s capture. The
    dense+query parts are added where `heads` has their heads; `answer_size` (weighted by
    `size_weight`) only where `size_weight` > 0.

    A recorded look (`batch["token_labels"]` IGNORE throughout: only its target's box is known) feeds
    only the parts that need no more than that box: the grid rows and columns, the box (and offsets) on
    the target's own tokens, the attention on them, the answer box. The token classes (vision, the
    label part of position) and the query's label are masked for it, never made up."""
    torch = _torch()
    F = torch.nn.functional
    b = image_mask.shape[0]
    labels, boxes = batch["token_labels"], batch["token_boxes"]  # [B, N], [B, N, 4]
    cols = heads["col"].out_features
    n = labels.shape[1]
    grid_row = (torch.arange(n, device=labels.device) // cols).expand(b, n)
    grid_col = (torch.arange(n, device=labels.device) % cols).expand(b, n)
    embeds = seen["embeds"][image_mask].view(b, n, -1)
    inner = seen["in"][image_mask].view(b, n, -1)
    target = batch["target_tokens"]  # [B, N] bool: the target's tokens
    on_object = (labels > 0) | target  # a recorded look's only known object is its target
    rows = heads["row"].out_features
    centre = torch.stack([(grid_col + 0.5) / cols, (grid_row + 0.5) / rows], -1).float()  # [B, N, 2]
    scale = boxes.new_tensor([cols, rows, cols, rows])
    offset = (boxes - centre.repeat(1, 1, 2)) * scale  # box edges from the token's centre, in tokens
    out = {"vision": _cross_entropy(heads["vision"](embeds).flatten(0, 1), labels.flatten()),
           "position": (F.cross_entropy(heads["row"](inner).flatten(0, 1).float(), grid_row.flatten())
                        + F.cross_entropy(heads["col"](inner).flatten(0, 1).float(), grid_col.flatten())
                        + _cross_entropy(heads["label"](inner).flatten(0, 1), labels.flatten())),
           "box": 4 * F.smooth_l1_loss(heads["box"](inner)[on_object].float(), boxes[on_object],
                                       beta=0.05)}
    if "offset" in heads:
        out["vision"] = out["vision"] + F.smooth_l1_loss(heads["offset"](embeds)[on_object].float(),
                                                         offset[on_object], beta=0.1)
    if "grid" in heads:
        out["position"] = out["position"] + 4 * F.smooth_l1_loss(heads["grid"](inner).float(), centre,
                                                                 beta=0.05)
    # Attention of the supervised head from each answer position to the image tokens.
    queries = batch["answer_queries"]  # [B, S] bool: positions that predict an answer token
    attn = seen["attn"][:, ATTENTION_HEAD]  # [B, S, S]
    image_attn = attn[image_mask[:, None, :].expand_as(attn)].view(b, attn.shape[1], n)
    mass = (image_attn * target[:, None, :]).sum(-1)  # [B, S]
    out["attention"] = -attention_weight * torch.log(mass[queries].float() + 1e-6).mean()
    if "query" in heads:
        target_labels = batch["target_label"][:, None].expand(b, queries.shape[1])[queries]
        out["query"] = _cross_entropy(heads["query"](seen["in"][queries]), target_labels)
    target_box = batch["target_box"][:, None, :].expand(b, queries.shape[1], 4)[queries]
    answer_box = heads["answer_box"](seen["out"][queries]).float()
    out["answer_box"] = 4 * F.smooth_l1_loss(answer_box, target_box, beta=0.05)
    if size_weight > 0:
        out["answer_size"] = size_weight * answer_size_loss(answer_box, target_box)
    return out
