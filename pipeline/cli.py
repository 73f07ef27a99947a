"""The ``sdfbake`` command: a thin adapter over the workflow and the stages.

    sdfbake bake INPUT... -o OUT [--config F] [-j N] [--until STAGE]
    sdfbake info FILE
    sdfbake render GRID [-o DIR] [--frames 36] [--size 512] [--elevation 20] [--mode frustum|pixel]
"""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
from pathlib import Path

import yaml

from sdfbake.pipeline.config import ConfigError, load_config

log = logging.getLogger("sdfbake")


def _absolute_inputs(entries: list[str], base: Path) -> list[str]:
    out = []
    for e in entries:
        out.append(e if e.startswith("pkg:") or Path(e).is_absolute() else str((base / e).resolve()))
    return out


def cmd_bake(args: argparse.Namespace) -> int:
    from sdfbake.pipeline import workflow

    overrides: dict = {}
    if args.inputs:
        overrides["inputs"] = list(args.inputs)
    if args.until:
        overrides["stop_after"] = args.until
    if args.resolution:
        overrides["sdf"] = {"resolution": args.resolution}
    cfg = load_config(args.config, overrides)
    if not cfg.inputs:
        raise ConfigError("no inputs: name mesh files, folders, globs or a manifest, or give --config")
    # Relative inputs are relative to where the user stands (or to the config file).
    base = Path(args.config).resolve().parent if (args.config and not args.inputs) else Path.cwd()
    out = Path(args.output).resolve()
    out.mkdir(parents=True, exist_ok=True)
    data = cfg.to_dict()
    data["inputs"] = _absolute_inputs(list(cfg.inputs), base)
    data["output"] = "."
    configfile = out / ".sdfbake-config.yaml"
    configfile.write_text(yaml.safe_dump(data, sort_keys=False))
    cmd = workflow.snakemake_command(configfile, out, args.jobs or workflow.cpu_count(), args.snakemake_args)
    log.info("running: %s", " ".join(cmd))
    rc = subprocess.call(cmd)
    summary = out / "summary.csv"
    if summary.exists():
        rows = summary.read_text().splitlines()[1:]
        bad = [r for r in rows if ",ok," not in r]
        print(f"{len(rows)} meshes, {len(rows) - len(bad)} ok; summary: {summary}")
        return 0 if not bad and rc == 0 else 2
    return rc or 1


def cmd_info(args: argparse.Namespace) -> int:
    from sdfbake.pipeline.grid import info_text, load_grid

    for path in args.files:
        print(info_text(load_grid(path)))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sdfbake", description="Bake meshes into sparse quantized SDF grids.")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command", required=True)

    b = sub.add_parser("bake", help="run the workflow on meshes (files, folders, globs, manifests)")
    b.add_argument("inputs", nargs="*", help="meshes; default: the config's inputs")
    b.add_argument("-o", "--output", default="results", help="output folder (default: results)")
    b.add_argument("--config", help="YAML config (validated against the schema)")
    b.add_argument("-j", "--jobs", type=int, default=0, help="cores for Snakemake (default: all)")
    b.add_argument("--until", choices=["repair", "sdf", "tile", "turntable", "validate"],
                   help="stop after this stage")
    b.add_argument("--resolution", type=int, help="override sdf.resolution")
    b.add_argument("--snakemake-args", nargs=argparse.REMAINDER, default=[],
                   help="everything after this goes to snakemake (e.g. --executor slurm)")
    b.set_defaults(func=cmd_bake)

    i = sub.add_parser("info", help="print a grid file's metadata and sizes")
    i.add_argument("files", nargs="+")
    i.set_defaults(func=cmd_info)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(message)s")
    try:
        return args.func(args)
    except (ConfigError, ValueError, OSError) as exc:
        # Errors a user can act on; everything from the stages already names its file.
        print(f"sdfbake: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
