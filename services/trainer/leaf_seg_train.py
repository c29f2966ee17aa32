"""Train the learned leaf segmenter on generated scenes and export it as ONNX with a manifest.

    python -m services.trainer.leaf_seg_train --seeds 63000-63099 --minutes 20 \\
        --out services/perception/leaf_seg_model --cache /tmp/segdata

A tiny U-Net (LeafSegNet) reads the left image at the segmenter's working scale and predicts three
maps: leaf lamina, the leaf outline (so touching leaves come apart) and stems. Instances are made
from these maps at inference, without torch (services/perception/learned_segmentation.py). The
seeds must come from bench/seeds.py's LEAF_SEG_TRAINING_SEEDS, disjoint from every benchmark.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from services.trainer.leaf_seg_data import LEVEL_CYCLE, SegSample, cache_path, load_samples

__all__ = ["LeafSegNet", "train", "export", "main"]

logger = logging.getLogger(__name__)

WORK_SCALE = 0.4
CHANNELS = (8, 16, 32, 48)
OUTPUTS = ("leaf", "boundary", "stem")
INPUT_NAME = "image"
OUTPUT_NAME = "logits"
MULTIPLE_PX = 16  # the input's sides must be a multiple of this (four stride-2 stages)


def _conv(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class LeafSegNet(nn.Module):
    """Encoder to 1/16, decoder back to 1/2 of the input, logits upsampled to the input's size.

    The first stage is strided: at the working scale a leaf is ≥ 20 px across, and full-resolution
    convolutions would cost most of the time budget for detail the outline band does not need.
    """

    def __init__(self, channels: Sequence[int] = CHANNELS) -> None:
        super().__init__()
        c0, c1, c2, c3 = channels
        self.stem = nn.Sequential(_conv(3, c0, 2), _conv(c0, c0))
        self.down2 = nn.Sequential(_conv(c0, c1, 2), _conv(c1, c1))
        self.down3 = nn.Sequential(_conv(c1, c2, 2), _conv(c2, c2))
        self.down4 = nn.Sequential(_conv(c2, c3, 2), _conv(c3, c3, dilation=2), _conv(c3, c3, dilation=4))
        self.up3 = _conv(c3 + c2, c2)
        self.up2 = _conv(c2 + c1, c1)
        self.up1 = nn.Sequential(_conv(c1 + c0, c0), _conv(c0, c0))
        self.head = nn.Conv2d(c0, len(OUTPUTS), 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s1 = self.stem(x)
        s2 = self.down2(s1)
        s3 = self.down3(s2)
        s4 = self.down4(s3)
        u = self.up3(torch.cat([F.interpolate(s4, scale_factor=2.0, mode="nearest"), s3], 1))
        u = self.up2(torch.cat([F.interpolate(u, scale_factor=2.0, mode="nearest"), s2], 1))
        u = self.up1(torch.cat([F.interpolate(u, scale_factor=2.0, mode="nearest"), s1], 1))
        return F.interpolate(self.head(u), scale_factor=2.0, mode="bilinear", align_corners=False)


def _stack(samples: Sequence[SegSample]) -> tuple[np.ndarray, np.ndarray]:
    images = np.stack([s.image_bgr for s in samples])  # (N, H, W, 3) uint8
    targets = np.stack([np.stack([s.leaf, s.boundary, s.stem]) for s in samples])  # (N, 3, H, W) uint8
    return images, targets


def _augment(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Photometric nuisances beyond the generator's: gain, contrast, colour cast, blur, noise."""
    x = img.astype(np.float32)
    x = x * rng.uniform(0.7, 1.3) + rng.uniform(-20, 20)
    x = (x - x.mean()) * rng.uniform(0.8, 1.2) + x.mean()
    x = x * rng.uniform(0.9, 1.1, size=3)[None, None, :]
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.5, 1.5))
    if rng.random() < 0.5:
        x = x + rng.normal(0, rng.uniform(1, 6), x.shape)
    return np.clip(x, 0, 255)


def _batch(images: np.ndarray, targets: np.ndarray, idx: np.ndarray, crop: int,
           rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    h, w = images.shape[1:3]
    xs, ys = [], []
    for i in idx:
        y0, x0 = int(rng.integers(0, h - crop + 1)), int(rng.integers(0, w - crop + 1))
        im = _augment(images[i, y0:y0 + crop, x0:x0 + crop], rng)
        tg = targets[i, :, y0:y0 + crop, x0:x0 + crop]
        if rng.random() < 0.5:
            im, tg = im[:, ::-1], tg[:, :, ::-1]
        if rng.random() < 0.5:
            im, tg = im[::-1], tg[:, ::-1]
        xs.append(np.ascontiguousarray(im.transpose(2, 0, 1)) / 255.0)
        ys.append(np.ascontiguousarray(tg))
    return torch.from_numpy(np.stack(xs)).float(), torch.from_numpy(np.stack(ys)).float()


def _loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    leaf = F.binary_cross_entropy_with_logits(logits[:, 0], target[:, 0])
    # The outline band is thin: weight it up, and judge it only on and near leaves.
    near = F.max_pool2d(target[:, :1], 5, 1, 2)[:, 0]
    bnd = F.binary_cross_entropy_with_logits(logits[:, 1], target[:, 1], reduction="none",
                                             pos_weight=torch.tensor(3.0))
    bnd = (bnd * near).sum() / near.sum().clamp(min=1.0)
    stem = F.binary_cross_entropy_with_logits(logits[:, 2], target[:, 2], pos_weight=torch.tensor(2.0))
    return leaf + bnd + 0.5 * stem


def train(samples: Sequence[SegSample], *, minutes: float, crop: int = 192, batch: int = 6, lr: float = 3e-3,
          seed: int = 0, more: Callable[[], Sequence[SegSample]] | None = None,
          steps: int | None = None) -> tuple[LeafSegNet, dict[str, float]]:
    """Train for `minutes` of wall time (or `steps` steps), the learning rate on a cosine over it.

    `more`, when given, is asked every 50 steps for the full sample list again (scenes a renderer
    beside the training has cached since): the set only grows.
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    images, targets = _stack(samples)
    used = len(samples)
    net = LeafSegNet()
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    t0 = time.perf_counter()
    budget_s = minutes * 60
    step, losses = 0, []
    net.train()
    # The schedule runs on wall time, not on a step count: on a shared machine the step time
    # changes as other work comes and goes.
    while (steps is None and time.perf_counter() - t0 < budget_s) or (steps is not None and step < steps):
        idx = rng.integers(0, len(images), batch)
        x, y = _batch(images, targets, idx, crop, rng)
        frac = step / steps if steps is not None else (time.perf_counter() - t0) / budget_s
        for group in opt.param_groups:
            group["lr"] = lr * 0.5 * (1 + np.cos(np.pi * min(frac, 1.0))) if step > 20 else lr * (step + 1) / 21
        loss = _loss(net(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        step += 1
        if step % 50 == 0 and more is not None:
            grown = more()
            if len(grown) > used:
                images, targets = _stack(grown)
                used = len(grown)
        if step % 25 == 0:
            logger.info("leaf-seg: step %d, %.0f s, %d scenes, loss %.4f", step, time.perf_counter() - t0, used,
                        float(np.mean(losses[-25:])))
    net.eval()
    return net, {"steps": step, "final_loss": float(np.mean(losses[-100:])), "seconds": time.perf_counter() - t0,
                 "scenes_used": used}


def export(net: LeafSegNet, path: Path) -> None:
    dummy = torch.zeros(1, 3, 432, 576)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r".*legacy TorchScript-based ONNX export", category=DeprecationWarning)
        torch.onnx.export(net, (dummy,), str(path), dynamo=False, opset_version=17, input_names=[INPUT_NAME],
                          output_names=[OUTPUT_NAME], do_constant_folding=True,
                          dynamic_axes={INPUT_NAME: {2: "H", 3: "W"}, OUTPUT_NAME: {2: "H", 3: "W"}})


def _seed_ranges(spec: str) -> list[range]:
    """'63000-63079,63200-63239' → [range(63000, 63080), range(63200, 63240)] (inclusive ends)."""
    out = []
    for part in spec.split(","):
        lo, _, hi = part.strip().partition("-")
        try:
            first, last = int(lo), int(hi or lo)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{part!r} is not a seed or seed range like 63000-63099") from exc
        if last < first:
            raise argparse.ArgumentTypeError(f"{part!r}: the range ends before it starts")
        out.append(range(first, last + 1))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.trainer.leaf_seg_train", description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=_seed_ranges, default=_seed_ranges("63000-63099"),
                        help="training scene seeds as inclusive ranges, e.g. 63000-63079,63200-63239")
    parser.add_argument("--minutes", type=float, default=20.0, help="training wall time")
    parser.add_argument("--steps", type=int, default=None, help="a fixed step count instead of --minutes")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--cache", type=Path, default=None, help="folder for rendered samples (reused)")
    parser.add_argument("--cached-only", action="store_true",
                        help="train on the seeds already in --cache, picking up newly cached ones as it goes "
                        "(a renderer may fill the cache beside it); the manifest lists the seeds used")
    parser.add_argument("--out", type=Path, default=Path("services/perception/leaf_seg_model"))
    args = parser.parse_args(argv)
    if args.minutes <= 0:
        parser.error("--minutes must be positive")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(1)
    def cached() -> list[SegSample]:
        present = [seed for r in args.seeds for seed in r if args.cache and cache_path(args.cache, seed, WORK_SCALE).is_file()]
        out = []
        for seed in present:
            try:
                out += load_samples(range(seed, seed + 1), WORK_SCALE, args.cache)
            except Exception:  # noqa: BLE001 - a file the renderer beside us is still writing (BadZipFile, EOF...)
                continue
        return out

    if args.cached_only:
        if args.cache is None:
            parser.error("--cached-only needs --cache")
        samples = cached()
        if not samples:
            parser.error(f"no cached scene of {args.seeds} in {args.cache}")
    else:
        samples = [s for r in args.seeds for s in load_samples(r, WORK_SCALE, args.cache)]
    net, report = train(samples, minutes=args.minutes, more=cached if args.cached_only else None, steps=args.steps)
    used_seeds = sorted(s.seed for s in (cached() if args.cached_only else samples))[: int(report["scenes_used"])]
    args.out.mkdir(parents=True, exist_ok=True)
    model_path = args.out / "model.onnx"
    export(net, model_path)
    digest = hashlib.sha256(model_path.read_bytes()).hexdigest()
    manifest = {
        "kind": "leaf_segmenter",
        "sha256": digest,
        "created_at": datetime.now(UTC).isoformat(),
        "command": "python -m services.trainer.leaf_seg_train " + " ".join(argv if argv is not None else sys.argv[1:]),
        "input": {"name": INPUT_NAME, "layout": "NCHW", "channels": "BGR / 255", "scale": WORK_SCALE,
                  "multiple_px": MULTIPLE_PX},
        "output": {"name": OUTPUT_NAME, "channels": list(OUTPUTS), "activation": "logits (sigmoid)"},
        "architecture": {"name": "LeafSegNet", "channels": list(CHANNELS),
                         "parameters": int(sum(p.numel() for p in net.parameters()))},
        "data": {"generator": "services.sim (generate_world + render_pair, DEFAULT_CALIBRATION)",
                 "seed_ranges": [[r.start, r.stop - 1] for r in args.seeds], "scenes": len(used_seeds),
                 "seeds_used": used_seeds,
                 "levels": list(LEVEL_CYCLE),
                 "level_of_seed": "LEVEL_CYCLE[seed % len(LEVEL_CYCLE)]",
                 "targets": "leaf = labels > 0; boundary = leaf px with another label in 3x3; stem = stem_mask"},
        "recipe": {"crop_px": 192, "batch": 6, "optimizer": "AdamW lr 3e-3 cosine, wd 1e-4", "minutes": args.minutes,
                   "augment": "gain, offset, contrast, colour cast ±10 %, blur, noise, flips", **report},
    }
    (args.out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    logger.info("leaf-seg: wrote %s (%s)", model_path, digest[:12])
    return 0


if __name__ == "__main__":
    sys.exit(main())
