"""Training the reference EyeVLA (`eyevla-export train`): one of `export/`'s three jobs (beside building
bundles and writing stand-in checkpoints).

- `data`: train-split episodes -> model inputs and answers, the curriculum, held-out samples;
- `auxiliary`: the training-only losses that teach a small model to ground;
- `run`: the model, the loss, the loop, checkpoints, `--resume`, the held-out eval, `train-log.json`;
- `state`: a run's resume state packed for the repository (`python -m export.train.state`), and a run
  started from a shipped checkpoint's weights;
- `curve`: the learning curve (held-out IoU > 0.5 and CR@1 against samples seen) from `train-log.json`.
"""

from export.train.run import TrainConfig, TrainError, train

__all__ = ["TrainConfig", "TrainError", "train"]
