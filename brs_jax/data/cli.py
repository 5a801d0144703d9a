"""``python -m brs_jax.data {info,stats,convert,verify,show}``: thin shells over the functions of this package."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from collections.abc import Sequence
from typing import Any

import h5py
import numpy as np

from brs_jax import layout
from brs_jax.data import keys
from brs_jax.data.h5io import DataError, dataset_names, expand_paths, list_episodes, open_group, read_attrs
from brs_jax.data.taskspec import file_task_spec, resolve_task_spec

PATHS_HELP = "HDF5 files, directories (searched recursively for *.h5/*.hdf5/*.he5) or glob patterns"
TASK_HELP = (
    "reference task name, used when the files carry no brs_jax_task_spec attribute; one of "
    + ", ".join(sorted(layout.REFERENCE_TASKS))
)


def _scalar(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, bytes):
        return v.decode(errors="replace")
    return v


def file_info(path: str) -> dict[str, Any]:
    """What ``info`` prints for one file: layout, episode lengths, rates, task, and every key's shape/dtype
    (per-step shapes that differ between episodes are listed as all the variants)."""
    refs = list_episodes(path)
    attrs = read_attrs(path)
    rates: dict[str, float] = {}
    shapes: dict[str, set[str]] = {}
    with h5py.File(path, "r") as f:
        for r in refs:
            g = open_group(f, r)
            for k, v in g.attrs.items():
                if k == keys.ATTR_RECORDING_FREQ or k.startswith(keys.ATTR_OBS_FREQ_PREFIX):
                    rates.setdefault(k, float(np.asarray(v)))
            for n in dataset_names(g):
                d = g[n]
                shapes.setdefault(n, set()).add(f"{('T', *d.shape[1:])} {d.dtype}".replace("'", ""))
    lengths = np.array([r.length for r in refs])
    freq = rates.get(keys.ATTR_RECORDING_FREQ, float(layout.POLICY_HZ))
    spec = file_task_spec(path)
    return {
        "path": path,
        "layout": refs[0].layout,
        "episodes": len(refs),
        "steps": int(lengths.sum()),
        "length_min": int(lengths.min()),
        "length_median": float(np.median(lengths)),
        "length_max": int(lengths.max()),
        "duration_s": float(lengths.sum() / freq),
        "rates_hz": rates,
        "task_spec": None if spec is None else json.loads(json.dumps(spec.__dict__)),
        "file_attrs": {
            k: _scalar(v) if not isinstance(v, np.ndarray) else [_scalar(x) for x in v.tolist()]
            for k, v in attrs.items()
            if not k.startswith(keys.ATTR_OBS_FREQ_PREFIX)
        },
        "keys": {k: sorted(v) for k, v in shapes.items()},
    }


def _print_info(info: dict[str, Any]) -> None:
    print(
        f"{info['path']}: {info['layout']} file, {info['episodes']} episode(s), {info['steps']} steps "
        f"({info['duration_s']:.1f} s); length min/median/max {info['length_min']}/{info['length_median']:g}/"
        f"{info['length_max']}"
    )
    if info["rates_hz"]:
        print("  rates (Hz): " + ", ".join(f"{k}={v:g}" for k, v in sorted(info["rates_hz"].items())))
    if info["task_spec"]:
        print(f"  task spec ({keys.ATTR_TASK_SPEC}): {info['task_spec']}")
    for k, v in info["file_attrs"].items():
        if k != keys.ATTR_TASK_SPEC:
            print(f"  @{k} = {v}")
    for k, v in info["keys"].items():
        print(f"  {k}: {' | '.join(v)}")


def _print_skipped(skipped: list[str]) -> None:
    if skipped:
        print(f"note: {len(skipped)} file(s) not named *.h5/*.hdf5/*.he5 skipped, e.g. {skipped[0]}")


def cmd_info(args: argparse.Namespace) -> int:
    files, skipped = expand_paths(args.paths)
    infos = []
    for p in files:
        try:
            infos.append(file_info(p))
        except (DataError, OSError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    if args.json:
        print(json.dumps(infos, indent=1))
    else:
        for info in infos:
            _print_info(info)
        if len(infos) > 1:
            print(
                f"total: {len(infos)} files, {sum(i['episodes'] for i in infos)} episodes, "
                f"{sum(i['steps'] for i in infos)} steps"
            )
        _print_skipped(skipped)
    return 0


def cmd_stats(args: argparse.Namespace) -> int:
    from brs_jax.data.stats import compute_norm_stats

    files, _ = expand_paths(args.paths)
    stats = compute_norm_stats(files, resolve_task_spec(files, args.task))
    if args.out:
        stats.save(args.out)
        print(f"wrote {args.out}")
    print(f"{stats.source}")
    for k, v in stats.observed.items():
        fmt = lambda xs: "[" + ", ".join(f"{x:.4g}" for x in xs) + "]"  # noqa: E731
        print(
            f"  {k} ({v['shape'][0]}): min {fmt(v['min'])} max {fmt(v['max'])} mean {fmt(v['mean'])} "
            f"std {fmt(v['std'])}"
        )
    return 0


def cmd_convert(args: argparse.Namespace) -> int:
    files, _ = expand_paths(args.paths)
    if args.to == "training":
        from brs_jax.data.convert import convert_recordings

        n = convert_recordings(
            files,
            args.out,
            task_spec=resolve_task_spec(files, args.task),
            keep_images=not args.drop_images,
        )
        print(f"wrote {args.out}: {n} episode(s)")
    else:
        try:
            from brs_jax.data.rlds import export_rlds
        except ModuleNotFoundError as e:
            if e.name != "tensorflow_datasets":
                raise
            print(f"error: {e}", file=sys.stderr)  # the optional extra is missing; the message says which
            return 2
        target = export_rlds(files, args.out, overwrite=args.overwrite)
        print(f"wrote {target}")
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    from brs_jax.data.verify import verify_files

    files, skipped = expand_paths(args.paths)
    problems = verify_files(files, deep=not args.quick, min_length=args.min_length)
    for p in problems:
        print(p)
    _print_skipped(skipped)
    errors = sum(p.severity == "error" for p in problems)
    warnings = len(problems) - errors
    print(f"{len(files)} file(s) checked: {errors} error(s), {warnings} warning(s)")
    return 1 if errors else 0


def cmd_show(args: argparse.Namespace) -> int:
    from brs_jax.data.show import show_episode

    spec = None
    with contextlib.suppress(DataError):  # the crop box is only drawn when the task is known
        spec = resolve_task_spec([args.path], args.task)
    out = (
        args.out or os.path.splitext(os.path.basename(args.path))[0] + f"-ep{args.episode}-t{args.frame}.png"
    )
    print(f"wrote {show_episode(args.path, out, episode=args.episode, frame=args.frame, task_spec=spec)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m brs_jax.data",
        description="Inspect, check, convert and plot BRS datasets (training HDF5 files and JoyLo recordings).",
    )
    subparsers = p.add_subparsers(dest="command", required=True)

    def sub_add_parser(name: str, help: str, description: str | None = None) -> argparse.ArgumentParser:
        return subparsers.add_parser(name, help=help, description=description or help)

    s = sub_add_parser("info", help="episodes, lengths, keys, shapes and rates of each file")
    s.add_argument("paths", nargs="+", help=PATHS_HELP)
    s.add_argument("--json", action="store_true", help="print one JSON document instead of text")
    s.set_defaults(func=cmd_info)

    s = sub_add_parser("stats", help="normalisation statistics (one pass over the low-dimensional fields)")
    s.add_argument("paths", nargs="+", help=PATHS_HELP)
    s.add_argument("--task", default="", help=TASK_HELP)
    s.add_argument(
        "--out", default="", help="write the NormStats JSON here (the format saved in checkpoints)"
    )
    s.set_defaults(func=cmd_stats)

    s = sub_add_parser(
        "convert",
        help="recordings -> one training file (--to training), or any BRS files -> TFDS/RLDS (--to tfds)",
        description="--to training: odometry into the base frame and link poses by forward kinematics, as the "
        "reference post-processing, point clouds as recorded (the loaders subsample). --to tfds: step-level RLDS records in array_record format (no TensorFlow).",
    )
    s.add_argument("paths", nargs="+", help=PATHS_HELP)
    s.add_argument("--to", choices=("training", "tfds"), required=True, help="output kind")
    s.add_argument("--out", required=True, help="training: the output .hdf5 file; tfds: the data directory")
    s.add_argument("--task", default="", help=TASK_HELP + " (training: the task spec stored in the file)")
    s.add_argument("--drop-images", action="store_true", help="training: leave out obs/rgb and obs/depth")
    s.add_argument("--overwrite", action="store_true", help="tfds: replace an existing export")
    s.set_defaults(func=cmd_convert)

    s = sub_add_parser(
        "verify",
        help="list every problem (missing keys, shapes, NaN/inf, empty/truncated episodes, broken files); "
        "exit code 1 if there are errors",
    )
    s.add_argument("paths", nargs="+", help=PATHS_HELP)
    s.add_argument(
        "--quick",
        action="store_true",
        help="skip the NaN/inf scan of point clouds (what the training loader checks)",
    )
    s.add_argument(
        "--min-length",
        type=int,
        default=1,
        help="fewest steps an episode may have, e.g. the observation window (default %(default)s)",
    )
    s.set_defaults(func=cmd_verify)

    s = sub_add_parser(
        "show", help="PNG: one frame's point cloud from above and the side + the episode's actions"
    )
    s.add_argument("path", help="one HDF5 file")
    s.add_argument("--episode", type=int, default=0, help="episode number in the file, 0-based (default 0)")
    s.add_argument("--frame", type=int, default=0, help="time step of the point cloud shown (default 0)")
    s.add_argument("--task", default="", help=TASK_HELP + " (draws the crop box)")
    s.add_argument(
        "--out", default="", help="PNG path (default <file>-ep<E>-t<T>.png in the current directory)"
    )
    s.set_defaults(func=cmd_show)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except DataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
