"""Train a bundled segmentation model: ``python -m pipeline.segmentation.train --help``.

Reproducible: the sample seeds, the patch-sampling seed and the torch seed are arguments and
are recorded in the card, with the epochs and the validation metrics. PyTorch is only needed
here (``pip install torch==2.13.0``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pipeline.segmentation.card import ChannelNorm, ModelCard, Provenance, write_card
from pipeline.segmentation.train.data import Scene, make_scene, parse_seeds
from pipeline.segmentation.train.unet import UNet

NORMS = {
    "red": (128.0, 64.0),
    "green": (128.0, 64.0),
    "blue": (128.0, 64.0),
    "nir": (128.0, 64.0),
    "ndsm": (2.0, 5.0),
    "dsm_slope": (15.0, 20.0),
    "ndsm_rough": (0.05, 0.1),
    "exg": (0.0, 0.2),
}
CLASSES = ["background", "building", "building_edge"]


def _patches(
    scenes: list[Scene], n: int, size: int, norm: tuple[np.ndarray, np.ndarray], rng
) -> tuple[np.ndarray, np.ndarray]:
    mean, std = norm
    xs = np.empty((n, scenes[0].channels.shape[0], size, size), np.float32)
    ys = np.empty((n, size, size), np.int64)
    for k in range(n):
        s = scenes[int(rng.integers(len(scenes)))]
        h, w = s.labels.shape
        r, c = int(rng.integers(0, h - size + 1)), int(rng.integers(0, w - size + 1))
        x = (s.channels[:, r : r + size, c : c + size] - mean) / std
        x = x * s.valid[r : r + size, c : c + size]
        y = s.labels[r : r + size, c : c + size]
        rot, flip = int(rng.integers(4)), bool(rng.integers(2))
        x, y = np.rot90(x, rot, (1, 2)), np.rot90(y, rot)
        if flip:
            x, y = x[:, :, ::-1], y[:, ::-1]
        xs[k], ys[k] = x, y
    return xs, ys


def _iou(model: nn.Module, scenes: list[Scene], norm, size: int) -> dict[str, float]:
    model.eval()
    inter = union = 0
    mean, std = norm
    with torch.no_grad():
        for s in scenes:
            h, w = (d // 8 * 8 for d in s.labels.shape)
            x = ((s.channels[:, :h, :w] - mean) / std) * s.valid[:h, :w]
            p = model(torch.from_numpy(np.ascontiguousarray(x[None]))).softmax(1)[0].numpy()
            pred = (p[1] + p[2]) > 0.5
            truth = s.labels[:h, :w] > 0
            inter += int((pred & truth).sum())
            union += int((pred | truth).sum())
    model.train()
    return {"pixel_iou": inter / max(union, 1)}


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--name", required=True)
    ap.add_argument("--version", default="1.0.0")
    ap.add_argument("--channels", default="red,green,blue,ndsm")
    ap.add_argument("--gsd-m", type=float, default=0.25)
    ap.add_argument("--width", type=int, default=8)
    ap.add_argument("--train-seeds", default="1000-1039")
    ap.add_argument("--val-seeds", default="1900-1901")
    ap.add_argument("--extent-m", type=float, default=200.0)
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--patches", type=int, default=400, help="patches per epoch")
    ap.add_argument("--patch-px", type=int, default=192)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--edge-weight", type=float, default=2.0, help="loss weight of edge class")
    ap.add_argument("--wall-weight", type=float, default=2.0, help="loss weight of shared walls")
    ap.add_argument("--seed", type=int, default=0, help="torch and patch-sampling seed")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/twin-train-cache"))
    ap.add_argument("--out", type=Path, default=Path(__file__).parents[2] / "models")
    return ap


def _train(
    model: nn.Module,
    train: list[Scene],
    val: list[Scene],
    norm: tuple[np.ndarray, np.ndarray],
    a: argparse.Namespace,
    rng: np.random.Generator,
) -> list[float]:
    """Train ``model`` in place (AdamW, one-cycle schedule, class- and wall-weighted cross
    entropy on fresh random patches each epoch); the validation pixel IoU after each epoch."""
    opt = torch.optim.AdamW(model.parameters(), lr=a.lr, weight_decay=1e-4)
    steps = a.epochs * (a.patches // a.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=a.lr, total_steps=steps)
    ce = nn.CrossEntropyLoss(reduction="none")
    pixel_w = torch.tensor([1.0, 1.0, a.edge_weight, a.wall_weight])

    def loss_fn(logits: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        # label 3 (shared wall) is class 2 (edge) with its own weight
        w = pixel_w[y]
        return (ce(logits, torch.where(y == 3, 2, y)) * w).sum() / w.sum()

    history = []
    for epoch in range(a.epochs):
        te = time.perf_counter()
        xs, ys = _patches(train, a.patches, a.patch_px, norm, rng)
        total = 0.0
        for b in range(0, a.patches - a.batch + 1, a.batch):
            x = torch.from_numpy(xs[b : b + a.batch])
            y = torch.from_numpy(ys[b : b + a.batch])
            opt.zero_grad()
            loss = loss_fn(model(x), y)
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item()
        m = _iou(model, val, norm, a.patch_px)
        history.append(m["pixel_iou"])
        print(
            f"epoch {epoch + 1}/{a.epochs} loss {total / (a.patches // a.batch):.4f} "
            f"val pixel IoU {m['pixel_iou']:.4f} ({time.perf_counter() - te:.0f} s)",
            flush=True,
        )
    return history


def _export_onnx(model: nn.Module, onnx_path: Path, n_channels: int) -> None:
    """The model as ONNX (opset 17, any batch and spatial size), written atomically."""
    model.eval()
    onnx_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = onnx_path.with_name(onnx_path.name + ".tmp")
    dummy = torch.zeros(1, n_channels, 256, 256)
    torch.onnx.export(
        model,
        (dummy,),
        str(tmp),
        input_names=["input"],
        output_names=["logits"],
        dynamic_axes={"input": {0: "n", 2: "h", 3: "w"}, "logits": {0: "n", 2: "h", 3: "w"}},
        opset_version=17,
        dynamo=False,
    )
    tmp.replace(onnx_path)


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    torch.manual_seed(a.seed)
    torch.set_num_threads(a.threads)
    rng = np.random.default_rng(a.seed)
    names = a.channels.split(",")
    norm = (
        np.array([NORMS[n][0] for n in names], np.float32)[:, None, None],
        np.array([NORMS[n][1] for n in names], np.float32)[:, None, None],
    )
    t0 = time.perf_counter()
    train_seeds, val_seeds = parse_seeds(a.train_seeds), parse_seeds(a.val_seeds)
    train = [make_scene(s, a.cache, names, a.gsd_m, extent_m=a.extent_m) for s in train_seeds]
    val = [make_scene(s, a.cache, names, a.gsd_m, extent_m=a.extent_m) for s in val_seeds]
    print(f"data: {len(train)} train / {len(val)} val scenes, {time.perf_counter() - t0:.0f} s")

    model = UNet(len(names), len(CLASSES), a.width)
    history = _train(model, train, val, norm, a, rng)
    onnx_path = a.out / f"{a.name}.onnx"
    _export_onnx(model, onnx_path, len(names))
    card = ModelCard(
        name=a.name,
        version=a.version,
        description=f"U-Net (width {a.width}) building segmentation from {', '.join(names)}.",
        channels=[ChannelNorm(name=n, mean=NORMS[n][0], std=NORMS[n][1]) for n in names],
        gsd_m=a.gsd_m,
        window_px=256,
        overlap_px=32,
        classes=CLASSES,
        building_class=1,
        edge_class=2,
        output="logits",
        input_name="input",
        licence="MIT (weights trained by twin-pipeline on synthetic data)",
        provenance=Provenance(
            data=(
                f"pipeline.sample.generate_sample surveys, {a.extent_m:g} m at 0.1 m GSD, "
                f"resampled to {a.gsd_m} m"
            ),
            train_seeds=train_seeds,
            validation_seeds=val_seeds,
            torch_seed=a.seed,
            epochs=a.epochs,
            patches_per_epoch=a.patches,
            validation_metrics={"pixel_iou": round(history[-1], 4)},
            script=(
                "python -m pipeline.segmentation.train "
                + " ".join(f"{k}" for k in (argv or __import__("sys").argv[1:]))
            ),
            patch_px=a.patch_px,
            batch=a.batch,
            lr=a.lr,
            edge_weight=a.edge_weight,
            wall_weight=a.wall_weight,
            width=a.width,
            torch_version=torch.__version__,
            train_wall_s=round(time.perf_counter() - t0),
            val_pixel_iou_per_epoch=[round(h, 4) for h in history],
        ),
    )
    write_card(card, a.out / f"{a.name}.card.yaml")
    print(f"wrote {onnx_path} ({onnx_path.stat().st_size / 1e6:.2f} MB) and its card")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
