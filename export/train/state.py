"""A training run's resume state, for the repository and for the next machine.

- `pack(run, dest)`: the run directory in the form the repository keeps (`export/reference_resume/`):
  the fp32 weights (a one-off rounding to fp16 would move every weight by up to 2^-11 of itself), the
  tokenizer and preprocessor files, `train-log.json`, and `train-state.pt` with the optimizer's moments
  in bf16 (fp16 would flush Adam's second moments, often below 1e-8, to zero; bf16 keeps fp32's range;
  `torch.optim.Optimizer.load_state_dict` casts them back to the parameters' fp32). The folder is itself
  a run directory: copy it anywhere and `eyevla-export train --out COPY --resume --minutes M` goes on.
- `warm_start(checkpoint, out)`: a run directory that starts from a shipped checkpoint's weights (fresh
  optimizer and auxiliary heads, the eval task's curriculum stage throughout, the data position after
  the samples that checkpoint saw), with the checkpoint's own `train-log.json` kept under `history`, so
  the learning curve shows both. `eyevla-export train --out OUT --resume --minutes M` trains it.

`python -m export.train.state pack RUN DEST` / `python -m export.train.state warm CHECKPOINT OUT`.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from typing import Any

from export.train.run import LOG_FILE, STATE_FILE, TrainConfig

CHECKPOINT_FILES = ("config.json", "generation_config.json", "tokenizer.json", "tokenizer_config.json",
                    "chat_template.jinja", "preprocessor_config.json")


def _copy_checkpoint(src: Path, dest: Path) -> None:
    """The model in fp32 and the files `eyevla-export build` reads beside it."""
    import torch
    from transformers import Qwen2_5_VLForConditionalGeneration

    dest.mkdir(parents=True, exist_ok=True)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(src, dtype=torch.float32)
    model.save_pretrained(dest)
    for name in CHECKPOINT_FILES:
        if (src / name).is_file():
            shutil.copyfile(src / name, dest / name)


def pack(run: Path, dest: Path) -> Path:
    """`run`'s latest checkpoint and resume state into `dest` (replaced whole), moments in bf16."""
    import torch

    if not (run / STATE_FILE).is_file():
        raise FileNotFoundError(f"{run} holds no {STATE_FILE}: not a training run directory")
    tmp = dest.with_name(dest.name + ".packing")
    shutil.rmtree(tmp, ignore_errors=True)
    _copy_checkpoint(run, tmp)
    state = torch.load(run / STATE_FILE, weights_only=False)
    if state.get("optimizer") is not None:
        for moments in state["optimizer"]["state"].values():
            for key in ("exp_avg", "exp_avg_sq"):
                if key in moments:
                    moments[key] = moments[key].to(torch.bfloat16)
    torch.save(state, tmp / STATE_FILE)
    shutil.copyfile(run / LOG_FILE, tmp / LOG_FILE)
    shutil.rmtree(dest, ignore_errors=True)
    tmp.replace(dest)
    return dest


def warm_start(checkpoint: Path, out: Path, heads_first: int = 150, **config: Any) -> Path:
    """A run directory `out` (must not exist) that continues from `checkpoint`'s weights; its first
    `heads_first` steps train only the new auxiliary heads; `config`: TrainConfig fields the run keeps
    (`stages` defaults to "final", the rest to the checkpoint's log)."""
    import torch

    if out.exists():
        raise FileExistsError(f"{out} exists; choose a new directory")
    log_path = checkpoint / LOG_FILE
    previous = json.loads(log_path.read_text(encoding="utf-8")) if log_path.is_file() else {}
    before = previous.get("config", {})
    kept = {k: v for k, v in before.items() if k in TrainConfig.__dataclass_fields__}
    cfg = TrainConfig(**{**kept, "stages": "final", **config, "out": str(out)})
    samples = max([e.get("samples", 0) for e in previous.get("train", [])], default=0)
    _copy_checkpoint(checkpoint, out)
    history = [{"name": str(checkpoint), "config": before, "train": previous.get("train", []),
                "eval": previous.get("eval", []), "runs": previous.get("runs", [])}]
    history = previous.get("history", []) + history
    state = {"step": 0, "position": samples, "optimizer": None, "head": None, "elapsed_s": 0.0,
             "train": [], "eval": [], "config": {**cfg.__dict__, "image_size": list(cfg.image_size)},
             "runs": [], "history": history, "init": {"checkpoint": str(checkpoint), "samples": samples},
             "heads_first": heads_first}
    torch.save(state, out / STATE_FILE)
    (out / LOG_FILE).write_text(json.dumps({"config": state["config"], "runs": [], "train": [], "eval": [],
                                            "history": history}, indent=1) + "\n", encoding="utf-8")
    return out


def _image_size(text: str) -> tuple[int, int]:
    """"336x252" as (336, 252), checked as the runtime's preprocessing checks a model input size."""
    from edge.inference.preprocess import ImageSettings
    from export.onnx_export import parse_image_size

    try:
        width, height = parse_image_size(text)
        ImageSettings(width=width, height=height)
    except ValueError as exc:
        raise SystemExit(f"--image-size {text!r}: {exc}") from None
    return width, height


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m export.train.state", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("pack", help="RUN's resume state, compact, into DEST (replaced)")
    p.add_argument("run", type=Path)
    p.add_argument("dest", type=Path)
    w = sub.add_parser("warm", help="a run directory OUT continuing from CHECKPOINT's weights")
    w.add_argument("checkpoint", type=Path)
    w.add_argument("out", type=Path)
    w.add_argument("--stages", choices=("final", "full"), default="final")
    w.add_argument("--heads-first", type=int, default=150, help="steps that train only the new heads")
    w.add_argument("--image-size", default=None, metavar="WxH",
                   help="a new model input size (multiples of 28; default: the checkpoint's run's)")
    args = parser.parse_args(argv)
    if args.command == "pack":
        print(f"packed {pack(args.run, args.dest)}")
    else:
        config: dict[str, Any] = {"stages": args.stages}
        if args.image_size:
            config["image_size"] = _image_size(args.image_size)
        out = warm_start(args.checkpoint, args.out, args.heads_first, **config)
        print(f"wrote {out}; train it with `eyevla-export train --out {out} --resume --minutes M`")


if __name__ == "__main__":
    main()
