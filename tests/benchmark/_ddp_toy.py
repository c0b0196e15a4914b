"""Train the toy trainer once: ``python _ddp_toy.py DATA OUT BATCH EPOCHS`` (under torchrun or alone)."""

from __future__ import annotations

import json
import sys

import torch
from _toy_trainer import Toy

from benchmark.training import TrainOptions, run_training

if __name__ == "__main__":
    data, out, batch, epochs = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    torch.set_num_threads(1)
    res = run_training(Toy, data, out, config="tiny", options=TrainOptions(progress=False, seed=5, threads=1),
                       overrides={"batch_size": batch, "epochs": epochs, "n_train": 32})
    import os

    if os.environ.get("RANK", "0") == "0":
        print("RESULT " + json.dumps({"loss": [r["loss"] for r in res.history],
                                      "val_psnr": [r["val_psnr"] for r in res.history], "sha256": res.sha256}))
