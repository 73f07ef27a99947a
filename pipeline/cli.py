"""The ``sdfbake`` command: a thin adapter over the workflow and the stages.

    sdfbake bake INPUT... -o OUT [--config F] [-j N] [--until STAGE]
    sdfbake info FILE
    sdfbake render GRID [-o DIR] [--frames 36] [--size 512] [--elevation 20] [--mode frustum|pixel]
    sdfbake validate RESULT_DIR...
    sdfbake inspect RESULT_DIR_OR_GRID [--screenshot out.png]
"""

from __future__ import annotations

import argparse
import fcntl
import logging
import subprocess
import sys
from pathlib import Path

import yaml

from sdfbake.pipeline.config import ConfigError, load_config
from sdfbake.pipeline.errors import BakeError
from sdfbake.pipeline.workflow import STAGE_MARKERS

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
    # One bake per output folder at a time. The kernel drops this lock when the process dies,
    # even by SIGKILL, so a rerun after a crash never meets a stale Snakemake lock.
    lock = open(out / ".sdfbake.lock", "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise ConfigError(f"{out}: another sdfbake bake is running on this folder") from None
    cmd = workflow.snakemake_command(configfile, out, args.jobs or workflow.cpu_count(),
                                     ["--nolock", *args.snakemake_args])
    log.info("running: %s", " ".join(cmd))
    rc = subprocess.call(cmd)
    summary = out / "summary.csv"
    if not summary.exists():
        return rc or 2
    import csv

    rows = list(csv.DictReader(open(summary)))
    by_status: dict[str, list[str]] = {}
    for r in rows:
        by_status.setdefault(r["status"], []).append(r["name"])
    print(f"{len(rows)} meshes: " + ", ".join(f"{len(v)} {k}" for k, v in sorted(by_status.items())))
    for r in rows:
        if r["status"] != "ok":
            print(f"  {r['name']}: {r['status']}: {r['reason']}")
    print(f"summary: {summary}" + (f"\nreport:  {out / 'report.html'}" if (out / "report.html").exists() else ""))
    # 0: every mesh baked and passed; 1: some baked but failed validation; 2: some failed
    if rc != 0 or by_status.keys() - {"ok", "invalid"}:
        return 2
    return 1 if "invalid" in by_status else 0


def cmd_info(args: argparse.Namespace) -> int:
    from sdfbake.pipeline.grid import info_text, load_grid

    for path in args.files:
        print(info_text(load_grid(path)))
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    import dataclasses

    from sdfbake.pipeline.config import RenderConfig, load_config
    from sdfbake.renderer.turntable import render_turntable

    base = load_config(args.config).render if args.config else RenderConfig()
    changes = {k: v for k, v in (("frames", args.frames), ("size", args.size),
                                 ("elevation", args.elevation), ("mode", args.mode)) if v is not None}
    cfg = dataclasses.replace(base, **changes)
    grid = Path(args.grid)
    out = Path(args.output) if args.output else grid.parent / "turntable"
    stats = render_turntable(grid, out, cfg, threads=args.threads)
    print(f"{cfg.frames} frames in {stats.get('total_seconds', 0):.2f} s → {out}")
    return 0


def cmd_validate(args: argparse.Namespace) -> int:
    from sdfbake.pipeline.config import load_config
    from sdfbake.pipeline.validate import main_validate

    cfg = load_config(args.config).validate if args.config else None
    worst = 0
    for d in args.result_dirs:
        v = main_validate(d, cfg, threads=args.threads)
        verdict = "pass" if v["passed"] else "FAIL: " + "; ".join(v.get("reasons", []))
        print(f"{d}: {verdict}")
        worst = max(worst, 0 if v["passed"] else 1)
    return worst


def cmd_inspect(args: argparse.Namespace) -> int:
    from sdfbake.pipeline.inspect import inspect

    shot = inspect(args.path, screenshot=args.screenshot, show_far=args.far)
    if shot:
        print(shot)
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
    b.add_argument("--until", choices=list(STAGE_MARKERS),
                   help="stop after this stage")
    b.add_argument("--resolution", type=int, help="override sdf.resolution")
    b.add_argument("--snakemake-args", nargs=argparse.REMAINDER, default=[],
                   help="everything after this goes to snakemake (e.g. --executor slurm)")
    b.set_defaults(func=cmd_bake)

    i = sub.add_parser("info", help="print a grid file's metadata and sizes")
    i.add_argument("files", nargs="+")
    i.set_defaults(func=cmd_info)

    r = sub.add_parser("render", help="render a turntable of a grid with the compiled tracer")
    r.add_argument("grid", help="sdf.safetensors or an OpenVDB .vdb level set")
    r.add_argument("-o", "--output", help="folder (default: turntable/ beside the grid)")
    r.add_argument("--config", help="take the render section of this config")
    r.add_argument("--frames", type=int)
    r.add_argument("--size", type=int)
    r.add_argument("--elevation", type=float)
    r.add_argument("--mode", choices=["frustum", "pixel"])
    r.add_argument("--threads", type=int, default=0, help="0 = all cores")
    r.set_defaults(func=cmd_render)

    v = sub.add_parser("validate", help="check result folders against their meshes")
    v.add_argument("result_dirs", nargs="+", help="results/<name> folders")
    v.add_argument("--config", help="take the validate section (thresholds) of this config")
    v.add_argument("--threads", type=int, default=2)
    v.set_defaults(func=cmd_validate)

    n = sub.add_parser("inspect", help="look into a grid in a pyvista window")
    n.add_argument("path", help="a results/<name> folder or a grid file")
    n.add_argument("--screenshot", help="render the scene off-screen to this PNG instead")
    n.add_argument("--far", action="store_true", help="also outline the coarse far-field cells")
    n.set_defaults(func=cmd_inspect)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(message)s")
    try:
        return args.func(args)
    except BakeError as exc:
        print(f"sdfbake: error: {exc}", file=sys.stderr)
        return 2
    except (ConfigError, ValueError, OSError) as exc:
        # Errors a user can act on; everything from the stages already names its file.
        print(f"sdfbake: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
