"""``python -m brs_jax.export --workdir RUN --out BUNDLE``: turn a training checkpoint into an inference bundle
(params or EMA params, the model config and its family — WB-VIMA, RGB-DP or ACT —, NormStats, format version)
that the server and the evaluator load with ``brs_jax.checkpoint.load_bundle`` without any training state."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from brs_jax import checkpoint


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m brs_jax.export",
        description="Export an inference bundle (orbax directory) from a brs_jax training workdir.",
    )
    p.add_argument(
        "--workdir", required=True, help="training workdir (the one given to python -m brs_jax.train)"
    )
    p.add_argument("--out", required=True, help="bundle directory to create")
    ema = p.add_mutually_exclusive_group()
    ema.add_argument(
        "--ema", dest="ema", action="store_true", default=None, help="export the EMA params (error if none)"
    )
    ema.add_argument(
        "--no-ema", dest="ema", action="store_false", help="export the raw params even if EMA exists"
    )
    p.add_argument(
        "--step", type=int, help="checkpoint step to export (default: the latest); see WORKDIR/checkpoints/"
    )
    p.add_argument(
        "--best",
        action="store_true",
        help="export the checkpoint with the lowest validation L1 instead of the latest",
    )
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.ERROR)
    try:
        step = args.step
        if args.best:
            if step is not None:
                raise checkpoint.CheckpointError("--best and --step exclude each other")
            store = checkpoint.CheckpointStore(args.workdir, read_only=True)
            step = store.best_step()
            store.close()
            if step is None:
                raise checkpoint.CheckpointError(f"no checkpoint in {args.workdir} has validation metrics")
        bundle = checkpoint.export_bundle(
            args.workdir, args.out, ema=args.ema, step=step, overwrite=args.force
        )
    except checkpoint.CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    params = "EMA" if bundle.meta["ema"] else "raw"
    print(f"wrote {args.out} ({bundle.family} model, step {bundle.meta['step']}, {params} params)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
