"""Train the learned leaf segmenter on generated scenes and export it as ONNX with a manifest.

    python -m services.trainer.leaf_seg_train --seeds 63000-63399 --cached-only --minutes 30 \\
        --cache /tmp/segdata --out /tmp/leafseg_a
    python -m services.trainer.leaf_seg_train --seeds 63000-63399 --cached-only --minutes 15 --lr 1e-3 \\
        --background-p 0.5 --init /tmp/leafseg_a/model.onnx --cache /tmp/segdata --out services/perception/leaf_seg_model

(the shipped model's manifest holds the exact commands; `--cached-only` trains on the scenes a
renderer beside it has cached so far, listed in the manifest.)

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
from typing import Any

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


def _recolour_background(img: np.ndarray, plant: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Backgrounds in colours and textures the generator does not make (real benches, trays and
    labels differ from the rendered ones): the hue of everything that is not plant rotated, or a
    random smooth colour field with noise put in its place. Leaf and stem pixels are untouched."""
    if rng.random() < 0.6:
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV).astype(np.int32)
        hsv[..., 0] = (hsv[..., 0] + int(rng.integers(0, 180))) % 180
        hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(0.3, 1.6), 0, 255)
        hsv[..., 2] = np.clip(hsv[..., 2] * rng.uniform(0.6, 1.6), 0, 255)
        other = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2BGR)
    else:
        h, w = img.shape[:2]
        corners = rng.uniform(0, 255, (2, 2, 3)).astype(np.float32)
        field = cv2.resize(corners, (w, h), interpolation=cv2.INTER_LINEAR)
        other = np.clip(field + rng.normal(0, rng.uniform(2, 25), (h, w, 3)), 0, 255).astype(np.uint8)
    return np.where(plant[..., None], img, other)


def _batch(images: np.ndarray, targets: np.ndarray, idx: np.ndarray, crop: int,
           rng: np.random.Generator, background_p: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    h, w = images.shape[1:3]
    xs, ys = [], []
    for i in idx:
        y0, x0 = int(rng.integers(0, h - crop + 1)), int(rng.integers(0, w - crop + 1))
        raw = images[i, y0:y0 + crop, x0:x0 + crop]
        tg = targets[i, :, y0:y0 + crop, x0:x0 + crop]
        if rng.random() < background_p:
            # A 2 px margin: antialiased leaf edges keep their own background colour.
            plant = cv2.dilate((tg[0] | tg[2]).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            raw = _recolour_background(raw, plant, rng)
        im = _augment(raw, rng)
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
          steps: int | None = None, init: Path | None = None,
          background_p: float = 0.0) -> tuple[LeafSegNet, dict[str, float]]:
    """Train for `minutes` of wall time (or `steps` steps), the learning rate on a cosine over it.

    `more`, when given, is asked every 50 steps for the full sample list again (scenes a renderer
    beside the training has cached since): the set only grows.
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    images, targets = _stack(samples)
    used = len(samples)
    net = LeafSegNet()
    if init is not None:
        x0, _ = _batch(images, targets, rng.integers(0, len(images), 16), crop, rng)
        init_from_onnx(net, init, x0)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    t0 = time.perf_counter()
    budget_s = minutes * 60
    step, losses = 0, []
    net.train()
    # The schedule runs on wall time, not on a step count: on a shared machine the step time
    # changes as other work comes and goes.
    while (steps is None and time.perf_counter() - t0 < budget_s) or (steps is not None and step < steps):
        idx = rng.integers(0, len(images), batch)
        x, y = _batch(images, targets, idx, crop, rng, background_p)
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


def init_from_onnx(net: LeafSegNet, path: Path, calibration: torch.Tensor) -> None:
    """Start from an exported model: its convolutions (batch norm folded in at export) go back into
    `net`, and each batch norm is set so that, in training mode on `calibration`, it passes its
    input's statistics through unchanged — the net then computes what the file computes."""
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    init = {t.name: numpy_helper.to_array(t).copy() for t in model.graph.initializer}
    convs_file = [(init[n.input[1]], init[n.input[2]]) for n in model.graph.node if n.op_type == "Conv"]
    convs = [m for m in net.modules() if isinstance(m, nn.Conv2d)]
    norms = [m for m in net.modules() if isinstance(m, nn.BatchNorm2d)]
    if len(convs_file) != len(convs):
        raise ValueError(f"{path} has {len(convs_file)} convolutions, LeafSegNet {len(convs)}")
    with torch.no_grad():
        for conv, (w, _) in zip(convs, convs_file, strict=True):
            conv.weight.copy_(torch.from_numpy(w))
        assert net.head.bias is not None
        net.head.bias.copy_(torch.from_numpy(convs_file[-1][1]))
    bias = {id(bn): torch.from_numpy(b) for bn, (_, b) in zip(norms, convs_file[:-1], strict=True)}

    def calibrate(bn: nn.Module, args: tuple[torch.Tensor, ...]) -> None:
        assert isinstance(bn, nn.BatchNorm2d)
        x = args[0]
        mean, var = x.mean(dim=(0, 2, 3)), x.var(dim=(0, 2, 3), unbiased=False)
        assert bn.running_mean is not None and bn.running_var is not None
        with torch.no_grad():
            bn.weight.copy_(torch.sqrt(var + bn.eps))
            bn.bias.copy_(mean + bias[id(bn)])
            bn.running_mean.copy_(mean)
            bn.running_var.copy_(var)

    hooks = [bn.register_forward_pre_hook(calibrate) for bn in norms]
    net.train()
    with torch.no_grad():
        net(calibration)
    for hook in hooks:
        hook.remove()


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
    parser.add_argument("--init", type=Path, default=None, help="start from this exported model.onnx")
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--background-p", type=float, default=0.0,
                        help="share of crops whose non-plant pixels are recoloured (see _recolour_background)")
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
    net, report = train(samples, minutes=args.minutes, more=cached if args.cached_only else None,
                        steps=args.steps, init=args.init, background_p=args.background_p, lr=args.lr)
    used_seeds = sorted(s.seed for s in (cached() if args.cached_only else samples))[: int(report["scenes_used"])]
    args.out.mkdir(parents=True, exist_ok=True)
    model_path = args.out / "model.onnx"
    export(net, model_path)
    digest = hashlib.sha256(model_path.read_bytes()).hexdigest()
    manifest: dict[str, Any] = {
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
        "recipe": {"crop_px": 192, "batch": 6, "optimizer": f"AdamW lr {args.lr:g} cosine, wd 1e-4",
                   "minutes": args.minutes, "init": str(args.init) if args.init else None,
                   "background_p": args.background_p,
                   "augment": "gain, offset, contrast, colour cast ±10 %, blur, noise, flips", **report},
    }
    parent = args.init.parent / "manifest.json" if args.init else None
    # Fine-tuned from another export: its manifest (seeds, recipe) comes along, the lineage stays whole.
    manifest["parent"] = json.loads(parent.read_text()) if parent is not None and parent.is_file() else None
    (args.out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    logger.info("leaf-seg: wrote %s (%s)", model_path, digest[:12])
    return 0


if __name__ == "__main__":
    sys.exit(main())
