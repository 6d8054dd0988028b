"""Train the tiny crack U-Net on the project's own synthetic images and export it to ONNX.

Runs in a separate environment that has PyTorch (never a runtime dependency of tunnelreport)::

    python3 -m venv /work/torchenv
    /work/torchenv/bin/pip install torch==2.13.0 numpy opencv-python-headless onnx
    /work/torchenv/bin/python training/train_crack_unet.py --out /tmp/crackunet

Data: ``training/synth.py`` (procedural textures, rendered cracks, unlabelled joints / cables /
stains), seed ``--seed`` for training and ``--seed + 1000`` for the held-out synthetic set. The input
is :func:`tunnelreport.defects.preprocess.normalise_illumination` of the grey image, divided by
``INPUT_SCALE`` (the same code runs at inference). Every epoch writes ``epoch_NN.onnx``; the run
log ``train_log.json`` records the losses. Copy the chosen file to
``tunnelreport/defects/models/crack_unet.onnx``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "training"))

from synth import dataset  # noqa: E402

from tunnelreport.defects.preprocess import normalise_illumination  # noqa: E402

INPUT_SCALE = 3.0  # normalised z in +-6 -> network input in +-2


def block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
                         nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class TinyUNet(nn.Module):
    """Three-level U-Net, 1 input channel, 1 logit out; input H, W multiples of 8."""

    def __init__(self, ch: tuple[int, int, int, int] = (8, 16, 32, 48)):
        super().__init__()
        c0, c1, c2, c3 = ch
        self.e0, self.e1, self.e2, self.b = block(1, c0), block(c0, c1), block(c1, c2), block(c2, c3)
        self.d2, self.d1, self.d0 = block(c3 + c2, c2), block(c2 + c1, c1), block(c1 + c0, c0)
        self.head = nn.Conv2d(c0, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x0 = self.e0(x)
        x1 = self.e1(F.max_pool2d(x0, 2))
        x2 = self.e2(F.max_pool2d(x1, 2))
        xb = self.b(F.max_pool2d(x2, 2))
        y = self.d2(torch.cat([F.interpolate(xb, scale_factor=2.0, mode="nearest"), x2], 1))
        y = self.d1(torch.cat([F.interpolate(y, scale_factor=2.0, mode="nearest"), x1], 1))
        y = self.d0(torch.cat([F.interpolate(y, scale_factor=2.0, mode="nearest"), x0], 1))
        return self.head(y)


def prepare(imgs: np.ndarray) -> np.ndarray:
    return np.stack([normalise_illumination(im.astype(np.float32)) / INPUT_SCALE for im in imgs])[:, None]


def loss_fn(logit: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    # BCE with a positive weight (cracks are ~3 % of pixels) plus soft Dice for the thin structures.
    bce = F.binary_cross_entropy_with_logits(logit, target, pos_weight=torch.tensor(3.0))
    p = torch.sigmoid(logit)
    dice = 1 - (2 * (p * target).sum() + 1) / (p.sum() + target.sum() + 1)
    return bce + dice


def export(model: nn.Module, path: Path) -> None:
    model.eval()
    dummy = torch.zeros(1, 1, 64, 96)
    import warnings

    warnings.filterwarnings("ignore", category=DeprecationWarning)
    torch.onnx.export(model, dummy, str(path), input_names=["image"], output_names=["logit"],
                      dynamic_axes={"image": {2: "h", 3: "w"}, "logit": {2: "h", 3: "w"}}, opset_version=13,
                      dynamo=False)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=20261213)
    ap.add_argument("--n-train", type=int, default=4000)
    ap.add_argument("--n-val", type=int, default=200)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--resume", type=Path, default=None, help="start from this state_dict (.pt)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    a.out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    cache = a.out / f"data_{a.seed}_{a.n_train}_{a.n_val}_{a.size}.npz"
    if cache.exists():
        d = np.load(cache)
        xi, yi, xv, yv = d["xi"], d["yi"], d["xv"], d["yv"]
    else:
        xi, yi = dataset(a.seed, a.n_train, a.size, a.size)
        xv, yv = dataset(a.seed + 1000, a.n_val, a.size, a.size)
        np.savez_compressed(cache, xi=xi, yi=yi, xv=xv, yv=yv)
    X, Y = torch.from_numpy(prepare(xi)), torch.from_numpy(yi[:, None].astype(np.float32))
    XV, YV = torch.from_numpy(prepare(xv)), torch.from_numpy(yv[:, None].astype(np.float32))
    print(f"data {time.time() - t0:.0f} s, crack fraction {Y.mean():.4f}", flush=True)
    model = TinyUNet()
    if a.resume is not None:  # fine-tune a checkpoint (e.g. one more low-LR epoch)
        model.load_state_dict(torch.load(a.resume))
    n_params = sum(p.numel() for p in model.parameters())
    opt = torch.optim.AdamW(model.parameters(), lr=a.lr, weight_decay=1e-4)
    steps = a.epochs * (a.n_train // a.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=a.lr, total_steps=steps, pct_start=0.1)
    g = torch.Generator().manual_seed(a.seed)
    log = {"seed": a.seed, "n_train": a.n_train, "size": a.size, "params": n_params, "epochs": []}
    for ep in range(a.epochs):
        model.train()
        perm = torch.randperm(a.n_train, generator=g)
        tl = 0.0
        for i in range(a.n_train // a.batch):
            idx = perm[i * a.batch:(i + 1) * a.batch]
            x, y = X[idx], Y[idx]
            k = int(torch.randint(0, 4, (1,), generator=g))  # rotations / flips: cracks have no direction
            x, y = torch.rot90(x, k, (2, 3)), torch.rot90(y, k, (2, 3))
            if torch.rand(1, generator=g) < 0.5:
                x, y = x.flip(3), y.flip(3)
            loss = loss_fn(model(x), y)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            tl += float(loss.detach())
        model.eval()
        with torch.no_grad():
            lv = sum(float(loss_fn(model(XV[j:j + 50]), YV[j:j + 50])) for j in range(0, a.n_val, 50)) / (a.n_val / 50)
            pv = torch.sigmoid(model(XV)) > 0.5
            tp = float((pv & (YV > 0)).sum())
            f1 = 2 * tp / (float(pv.sum()) + float((YV > 0).sum()) + 1e-9)
        rec = {"epoch": ep, "train_loss": tl / (a.n_train // a.batch), "val_loss": lv, "val_f1_strict": f1,
               "elapsed_s": time.time() - t0}
        log["epochs"].append(rec)
        print(json.dumps(rec), flush=True)
        export(model, a.out / f"epoch_{ep:02d}.onnx")
        torch.save(model.state_dict(), a.out / f"epoch_{ep:02d}.pt")
        (a.out / "train_log.json").write_text(json.dumps(log, indent=2))


if __name__ == "__main__":
    main()
