"""`leafgrasp train`: build the self-supervised data set, train GraspPointCNN, export ONNX + manifest."""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from shared.errors import BadInput

__all__ = ["register", "train_default"]

logger = logging.getLogger(__name__)


def train_default(out_dir: Path, *, n_scenes: int, first_seed: int, threads: int, dataset_path: Path | None,
                  extra_datasets: list[Path], version: str | None, parent: str | None, overwrite: bool,
                  max_epochs: int) -> dict[str, object]:
    import torch

    from services.trainer.dataset import PatchDataset, merge
    from services.trainer.export import export_result
    from services.trainer.teacher import build_teacher_dataset
    from services.trainer.train import TrainConfig, train_graspcnn

    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    if dataset_path is not None and dataset_path.exists():
        dataset = PatchDataset.load(dataset_path)
        logger.warning("loaded %d samples from %s", len(dataset), dataset_path)
    else:
        dataset = build_teacher_dataset(range(first_seed, first_seed + n_scenes), progress=True)
        if dataset_path is not None:
            dataset.save(dataset_path)
    t_data = time.perf_counter() - t0
    for extra in extra_datasets:
        # Outcome-labelled samples (held → 1, failed → 0) override teacher labels for the same id.
        dataset = merge(dataset, PatchDataset.load(extra))
    if len(dataset) == 0:
        raise BadInput("the teacher produced no samples")
    result = train_graspcnn(dataset, TrainConfig(num_threads=threads, max_epochs=max_epochs))
    manifest = export_result(result, out_dir, version=version, parent=parent, overwrite=overwrite)
    summary = {
        "model_dir": str(out_dir),
        "version": manifest.version,
        "samples": len(dataset),
        "positives": dataset.positive_count,
        "data_seconds": round(t_data, 1),
        "train_seconds": round(result.report.wall_time_s, 1),
        "total_seconds": round(time.perf_counter() - t0, 1),
        "report": result.report.model_dump(mode="json"),
    }
    return summary


def cmd_train(args: argparse.Namespace) -> int:
    if args.n < 2:
        raise BadInput("--n must be at least 2 (the split is by scene)")
    summary = train_default(args.out, n_scenes=args.n, first_seed=args.seed, threads=args.threads,
                            dataset_path=args.dataset, extra_datasets=args.merge or [], version=args.version,
                            parent=args.parent, overwrite=args.overwrite, max_epochs=args.max_epochs)
    print(json.dumps(summary, indent=1))
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add `train` to the `leafgrasp` sub-commands."""
    p = sub.add_parser("train", help="self-supervised GraspPointCNN training on generated scenes")
    p.add_argument("--out", type=Path, required=True, help="model folder to write (model.onnx + manifest.json)")
    p.add_argument("--n", type=int, default=150, help="generated scenes for the teacher")
    p.add_argument("--seed", type=int, default=1000, help="first scene seed (training uses 1000–1999)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--dataset", type=Path, help="cache the teacher data set here (.npz), or reuse it")
    p.add_argument("--merge", type=Path, action="append", help="outcome-labelled data set (.npz) to merge")
    p.add_argument("--version", help="model version (default graspcnn-<sha>)")
    p.add_argument("--parent", help="version this model was trained from")
    p.add_argument("--max-epochs", type=int, default=200)
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=cmd_train)
