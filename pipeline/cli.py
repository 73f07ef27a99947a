"""The ``sdfbake`` command: a thin adapter over the workflow and the stages.

    sdfbake bake INPUT... -o OUT [--config F] [-j N] [--until STAGE] [--resolution N]
    sdfbake info FILE
    sdfbake render GRID [-o DIR] [--frames 36] [--size 512] [--elevation 20] [--mode frustum|pixel]
                        [--samples 1|4] [--no-ao] [--outputs png,exr,sheet,gif,heatmap]
    sdfbake validate RESULT_DIR...
    sdfbake inspect RESULT_DIR_OR_GRID [--screenshot out.png]
    sdfbake export GRID --dense N [-o OUT.npy] [--crop surface|domain|x0,y0,z0,x1,y1,z1]

Every number is checked here against the config schema's rule, so an error names the option.
The bake itself runs in :mod:`sdfbake.pipeline.bakerun`; docs/CLI.md shows a session.
"""

from __future__ import annotations

import argparse
import fcntl
import glob
import logging
import re
import sys
from pathlib import Path
from typing import Any

import yaml

from sdfbake.pipeline.config import ConfigError, load_config
from sdfbake.pipeline.errors import BakeError
from sdfbake.pipeline.workflow import STAGE_MARKERS

log = logging.getLogger("sdfbake")


EXIT_CODES = """exit codes:
  0    every mesh finished (bake: validated and passed, or "stopped after STAGE" with --until)
  1    every mesh baked, some failed validation (flagged in summary.csv and report.html)
  2    some mesh failed, or a usage, config or input error (nothing found, bad number, ...)
  130  interrupted by Ctrl-C (SIGINT); 143 by SIGTERM. The same command resumes the bake.
"""


class UsageError(ValueError):
    """A command line that cannot run: the message names the option or file and the problem."""


def _absolute_inputs(entries: list[str], base: Path) -> list[str]:
    out = []
    for e in entries:
        out.append(e if e.startswith("pkg:") or Path(e).is_absolute() else str((base / e).resolve()))
    return out


def _nothing_found(entries: list[str]) -> str:
    """Why each entry named no mesh: the message of the "no inputs found" error."""
    from sdfbake.pipeline.sources import MESH_SUFFIXES

    why = []
    for e in entries:
        p = Path(e)
        if glob.has_magic(e):
            why.append(f"{e} (a pattern that matched no file)")
        elif p.is_dir():
            why.append(f"{e} (a folder without {'/'.join(MESH_SUFFIXES)} files)")
        else:
            why.append(f"{e} (a manifest without entries)")
    return "no meshes found in: " + "; ".join(why)


def _output_folder(arg: str) -> Path:
    out = Path(arg).resolve()
    if out.exists() and not out.is_dir():
        raise UsageError(f"-o {arg}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"-o {arg}: cannot create the folder: {exc.strerror}") from None
    return out


def cmd_bake(args: argparse.Namespace) -> int:
    from sdfbake.pipeline import workflow
    from sdfbake.pipeline.atomic import write_bytes
    from sdfbake.pipeline.bakerun import run_bake
    from sdfbake.pipeline.config import validate_dict
    from sdfbake.pipeline.sources import resolve_inputs

    overrides: dict = {}
    if args.inputs:
        overrides["inputs"] = list(args.inputs)
    if args.until:
        overrides["stop_after"] = args.until
        if args.until == "samples":  # asking to stop after samples asks for samples
            overrides["samples"] = {"enabled": True}
    if args.resolution is not None:
        overrides["sdf"] = {"resolution": args.resolution}
    cfg = load_config(args.config, overrides)
    if not cfg.inputs:
        raise UsageError("no inputs: name mesh files, folders, globs or a manifest, or give --config")
    # Relative inputs are relative to where the user stands (or to the config file).
    base = Path(args.config).resolve().parent if (args.config and not args.inputs) else Path.cwd()
    out = _output_folder(args.output)
    # One bake per output folder at a time: the lock is taken before anything in it changes.
    # The kernel drops it when the process dies, even by SIGKILL, so a rerun after a crash
    # never meets a stale lock.
    lock = open(out / ".sdfbake.lock", "a")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise UsageError(f"{out}: another sdfbake bake is running on this folder") from None
    data = cfg.to_dict()
    data["inputs"] = _absolute_inputs(list(cfg.inputs), base)
    data["output"] = "."
    data["batch"]["jobs"] = workflow.job_layout(cfg.batch.jobs, args.snakemake_args)
    sources = {s.name: s.path for s in resolve_inputs(data["inputs"])}
    if not sources:
        raise UsageError(_nothing_found(data["inputs"]))
    configfile = out / ".sdfbake-config.yaml"
    write_bytes(configfile, yaml.safe_dump(data, sort_keys=False, allow_unicode=True).encode())
    cmd = workflow.snakemake_command(configfile, out, args.jobs or workflow.cpu_count(),
                                     ["--nolock", *args.snakemake_args])
    # chain jobs on this machine are forked from one warm server (shard jobs already run warm)
    serve = (data["batch"]["jobs"] == "chain" and workflow.runs_locally(args.snakemake_args)
             and cfg.batch.shard_size_for(len(sources)) <= 1)
    result = run_bake(cmd, out, sources, validate_dict(data, str(configfile)),
                      verbose=args.verbose, quiet=args.quiet, live=_live(args), forkserver=serve)
    return _report_bake(result, out, args.quiet)


def _live(args: argparse.Namespace) -> bool:
    if args.progress != "auto":
        return args.progress == "live"
    return sys.stdout.isatty() and not args.verbose and not args.quiet


def _report_bake(result, out: Path, quiet: bool) -> int:
    """Print the final table and the paths; return the exit code (see ``EXIT_CODES``)."""
    import csv

    from sdfbake.pipeline.progress import shown_path

    rows = list(csv.DictReader(open(out / "summary.csv", encoding="utf-8")))
    by_status: dict[str, list[str]] = {}
    for r in rows:
        by_status.setdefault(r["status"], []).append(r["name"])
    counts = ", ".join(f"{len(v)} {k}" for k, v in sorted(by_status.items()))
    head = f"{len(rows)} meshes: {counts}"
    if result.interrupted:
        head += f" (interrupted by {result.interrupted}; run the same command to resume)"
    print(head + f" in {result.seconds:.1f} s")
    for r in rows:
        if r["status"] in ("ok",) or r["status"].startswith("stopped after"):
            if quiet:
                continue
            print(f"  {r['name']:<24} {r['status']:<20} {shown_path(r['source'])}")
        else:
            stage = f" in {r['failed_stage']}" if r["failed_stage"] else ""
            print(f"  {r['name']:<24} {r['status'] + stage:<20} {r['reason']}")
    if result.engine_error:
        print(f"sdfbake: error: {result.engine_error}", file=sys.stderr)
    if not quiet:
        print(f"summary: {shown_path(out / 'summary.csv')}")
        if (out / "report.html").exists():
            print(f"report:  {shown_path(out / 'report.html')}")
        print(f"log:     {shown_path(result.log_path)}")
    if result.interrupted:
        return 130 if result.interrupted == "SIGINT" else 143
    finished = {"ok", "invalid"} | {k for k in by_status if k.startswith("stopped after")}
    if result.engine_error or by_status.keys() - finished:
        return 2
    return 1 if "invalid" in by_status else 0


def cmd_info(args: argparse.Namespace) -> int:
    from sdfbake.pipeline.grid import info_text, load_grid

    for path in args.files:
        print(info_text(load_grid(path)))
    return 0


TURNTABLE_FILES = re.compile(
    r"(frame_\d+\.(png|exr)|render\.json|contact_sheet\.png|turntable\.gif|queries_heatmap\.png"
    r"|\..+)")


def cmd_render(args: argparse.Namespace) -> int:
    import dataclasses

    from sdfbake.pipeline.atomic import atomic_dir
    from sdfbake.pipeline.config import RenderConfig, load_config
    from sdfbake.renderer.turntable import render_turntable

    base = load_config(args.config).render if args.config else RenderConfig()
    changes = {k: v for k, v in (("frames", args.frames), ("size", args.size),
                                 ("elevation", args.elevation), ("mode", args.mode),
                                 ("samples", args.samples), ("outputs", args.outputs)) if v is not None}
    if args.no_ao:
        changes["ambient_occlusion"] = False
    cfg = dataclasses.replace(base, **changes)
    grid = Path(args.grid)
    if not grid.is_file():
        raise UsageError(f"{grid}: no such grid file")
    out = Path(args.output) if args.output else grid.parent / "turntable"
    if out.exists() and not out.is_dir():
        raise UsageError(f"-o {out}: exists and is not a folder")
    # the folder is replaced whole (only the new frames remain), so it must hold nothing else
    others = sorted(p.name for p in out.iterdir() if not TURNTABLE_FILES.fullmatch(p.name)) \
        if out.is_dir() else []
    if others:
        raise UsageError(f"-o {out}: holds files that are not a turntable's ({', '.join(others[:3])}"
                         f"{', ...' if len(others) > 3 else ''}); name an empty or a turntable folder")
    with atomic_dir(out) as tmp:
        stats = render_turntable(grid, tmp, cfg, threads=args.threads)
    print(f"{cfg.frames} frames in {stats.get('total_seconds', 0):.2f} s → {out}")
    return 0


def cmd_validate(args: argparse.Namespace) -> int:
    from sdfbake.pipeline.config import load_config
    from sdfbake.pipeline.validate import validate_result_dir

    cfg = load_config(args.config).validate if args.config else None
    for d in args.result_dirs:
        p = Path(d)
        if not p.is_dir():
            raise UsageError(f"{d}: no such folder")
        if not (p / "bake.json").exists() and not (p / "repair.json").exists():
            raise UsageError(f"{d}: not a mesh folder of a bake (no bake.json, no repair.json); "
                             "name an OUT/<name> folder written by sdfbake bake")
    worst = 0
    for d in args.result_dirs:
        v = validate_result_dir(d, cfg, threads=args.threads)
        verdict = "pass" if v["passed"] else "FAIL: " + "; ".join(v.get("reasons", []))
        print(f"{d}: {verdict}")
        worst = max(worst, 0 if v["passed"] else 1)
    return worst


def cmd_inspect(args: argparse.Namespace) -> int:
    from sdfbake.pipeline.inspector import inspect

    shot = inspect(args.path, screenshot=args.screenshot, show_far=args.far)
    if shot:
        print(shot)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from sdfbake.pipeline.export import export_file

    grid = Path(args.grid)
    if not grid.is_file():
        raise UsageError(f"{grid}: no such grid file")
    out = Path(args.output) if args.output else grid.with_name(f"{grid.stem}_dense{args.dense}.npy")
    if out.suffix != ".npy":
        raise UsageError(f"-o {out}: the dense export is a .npy file")
    meta = export_file(grid, out, args.dense, args.crop)
    lo, hi = (" ".join(f"{x:.6g}" for x in v) for v in (meta["lo"], meta["hi"]))
    print(f"{args.dense}³ float32 → {out} (box {lo} … {hi}; {out.with_suffix('.json')})")
    return 0


def _turntable_outputs() -> list[str]:
    from sdfbake.pipeline.config import load_schema

    return load_schema()["properties"]["render"]["properties"]["outputs"]["items"]["enum"]


def _outputs(text: str) -> tuple[str, ...]:
    """An argparse type: a comma-separated list of turntable outputs (the schema's choices)."""
    allowed = _turntable_outputs()
    items = tuple(dict.fromkeys(t.strip() for t in text.split(",") if t.strip()))
    bad = [t for t in items if t not in allowed]
    if bad:
        raise argparse.ArgumentTypeError(f"{bad[0]!r}: not an output (choose from {', '.join(allowed)})")
    return items


def _schema_value(key: str, kind: type = int) -> Any:
    """An argparse type: a number checked against the config schema's rule for ``key``
    (``sdf.resolution``); argparse names the option in the error."""
    import math

    from sdfbake.pipeline.config import load_schema

    sub = load_schema()
    for part in key.split("."):
        sub = sub["properties"][part]
    rule = _describe(sub)

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: not {'an integer' if kind is int else 'a number'}"
                                             f" ({rule})") from None
        bad = not math.isfinite(value)
        bad = bad or ("minimum" in sub and value < sub["minimum"])
        bad = bad or ("maximum" in sub and value > sub["maximum"])
        bad = bad or ("exclusiveMinimum" in sub and value <= sub["exclusiveMinimum"])
        bad = bad or ("exclusiveMaximum" in sub and value >= sub["exclusiveMaximum"])
        bad = bad or ("multipleOf" in sub and value % sub["multipleOf"] != 0)
        if bad:
            raise argparse.ArgumentTypeError(f"{text}: must be {rule}")
        return value

    parse.__name__ = key  # argparse's "invalid <name> value" wording
    return parse


def _describe(sub: dict) -> str:
    words = ["an integer" if sub.get("type") == "integer" else "a number"]
    if "minimum" in sub and "maximum" in sub:
        words.append(f"from {sub['minimum']} to {sub['maximum']}")
    elif "minimum" in sub:
        words.append(f">= {sub['minimum']}")
    elif "maximum" in sub:
        words.append(f"<= {sub['maximum']}")
    if "exclusiveMinimum" in sub:
        words.append(f"> {sub['exclusiveMinimum']}")
    if "exclusiveMaximum" in sub:
        words.append(f"< {sub['exclusiveMaximum']}")
    if "multipleOf" in sub:
        words.append(f"and a multiple of {sub['multipleOf']}")
    return " ".join(words)


def _int_at_least(low: int, meaning: str = "") -> Any:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: not an integer") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{text}: must be an integer >= {low}{meaning}")
        return value

    parse.__name__ = "count"
    return parse


def _int_in(low: int, high: int) -> Any:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: not an integer") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{text}: must be an integer from {low} to {high}")
        return value

    parse.__name__ = "count"
    return parse


def _version() -> str:
    import sdfbake

    return f"sdfbake {sdfbake.__version__} (Python {sys.version.split()[0]})"


def build_parser() -> argparse.ArgumentParser:
    from sdfbake.pipeline.config import RenderConfig, SdfConfig

    fmt = argparse.RawDescriptionHelpFormatter
    common = argparse.ArgumentParser(add_help=False)
    # SUPPRESS: "sdfbake -v bake" and "sdfbake bake -v" both count (a subparser default
    # would otherwise overwrite the main parser's value)
    common.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                        help="also show the workflow engine's log and debug messages (default: off)")
    common.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                        help="print only failures and the final counts (default: off)")
    p = argparse.ArgumentParser(prog="sdfbake", parents=[common], formatter_class=fmt,
                                description="Bake meshes into sparse quantized SDF grids.",
                                epilog=EXIT_CODES)
    p.add_argument("--version", action="version", version=_version(),
                   help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    b = sub.add_parser("bake", parents=[common], formatter_class=fmt, epilog=EXIT_CODES,
                       help="run the workflow on meshes (files, folders, globs, manifests)",
                       description="Bake every mesh named by INPUT into OUT/<name>/, write "
                       "OUT/summary.csv and OUT/report.html. A mesh's folder name is its file "
                       "name's stem (with its parent folders when two inputs share a stem).")
    b.add_argument("inputs", nargs="*", metavar="INPUT",
                   help="mesh files, folders, globs or manifests (default: the config's inputs)")
    b.add_argument("-o", "--output", default="results", metavar="OUT",
                   help="output folder (default: results)")
    b.add_argument("--config", metavar="FILE",
                   help="YAML config, validated against the schema (default: built-in defaults)")
    b.add_argument("-j", "--jobs", type=_int_at_least(1), metavar="N",
                   help="cores the workflow may use at once (default: all cores of this machine)")
    b.add_argument("--until", choices=list(STAGE_MARKERS), metavar="STAGE",
                   help="stop after this stage: " + ", ".join(STAGE_MARKERS) +
                   " (default: validate, or the config's stop_after)")
    b.add_argument("--resolution", type=_schema_value("sdf.resolution"), metavar="N",
                   help=f"grid cells per axis (default: {SdfConfig.resolution}, or the config's "
                   "sdf.resolution)")
    b.add_argument("--progress", choices=["auto", "live", "lines"], default="auto",
                   help="live panel or one line per event (default: auto, the live panel on a "
                   "terminal)")
    b.add_argument("--snakemake-args", nargs=argparse.REMAINDER, default=[], metavar="ARG",
                   help="everything after this goes to snakemake, e.g. --executor slurm "
                   "(default: none)")
    b.set_defaults(func=cmd_bake)

    i = sub.add_parser("info", parents=[common], help="print a grid file's metadata and sizes")
    i.add_argument("files", nargs="+", metavar="FILE", help="sdf.safetensors or sdf.vdb files")
    i.set_defaults(func=cmd_info)

    r = sub.add_parser("render", parents=[common],
                       help="render a turntable of a grid with the compiled tracer")
    r.add_argument("grid", metavar="GRID", help="sdf.safetensors or an OpenVDB .vdb level set")
    r.add_argument("-o", "--output", metavar="DIR",
                   help="folder, replaced by the new frames (default: turntable/ beside the grid)")
    r.add_argument("--config", metavar="FILE",
                   help="take the render section of this config (default: built-in defaults)")
    rd = RenderConfig()
    r.add_argument("--frames", type=_schema_value("render.frames"), metavar="N",
                   help=f"frames around the turntable (default: {rd.frames})")
    r.add_argument("--size", type=_schema_value("render.size"), metavar="PX",
                   help=f"frame width and height, pixels (default: {rd.size})")
    r.add_argument("--elevation", type=_schema_value("render.elevation", float), metavar="DEG",
                   help=f"camera elevation, degrees (default: {rd.elevation:g})")
    r.add_argument("--mode", choices=["frustum", "pixel"],
                   help=f"frustum (cone) tracing or one ray a pixel (default: {rd.mode})")
    r.add_argument("--samples", type=int, choices=[1, 4],
                   help=f"anti-aliasing: rotated-grid samples on edge pixels (default: {rd.samples})")
    r.add_argument("--no-ao", action="store_true", help="no ambient occlusion (default: on)")
    r.add_argument("--outputs", type=_outputs, metavar="LIST",
                   help=f"comma-separated, from {','.join(_turntable_outputs())} "
                        f"(default: {','.join(rd.outputs)})")
    r.add_argument("--threads", type=_int_at_least(0, " (0 = all cores)"), default=0, metavar="N",
                   help="render threads (default: 0, all cores)")
    r.set_defaults(func=cmd_render)

    v = sub.add_parser("validate", parents=[common],
                       help="check result folders against their meshes")
    v.add_argument("result_dirs", nargs="+", metavar="DIR", help="OUT/<name> folders of a bake")
    v.add_argument("--config", metavar="FILE",
                   help="take the validate section (thresholds) of this config (default: "
                   "built-in thresholds)")
    v.add_argument("--threads", type=_int_at_least(1), default=2, metavar="N",
                   help="threads (default: 2)")
    v.set_defaults(func=cmd_validate)

    n = sub.add_parser("inspect", parents=[common], help="look into a grid in a pyvista window")
    n.add_argument("path", help="an OUT/<name> folder or a grid file")
    n.add_argument("--screenshot", metavar="PNG",
                   help="render the scene off-screen to this PNG instead (default: a window)")
    n.add_argument("--far", action="store_true",
                   help="also outline the coarse far-field cells (default: off)")
    n.set_defaults(func=cmd_inspect)

    from sdfbake.pipeline.export import MAX_DENSE

    e = sub.add_parser("export", parents=[common],
                       help="resample a grid onto a dense N³ lattice (.npy) for voxel models",
                       description="Write the grid's signed distances (world units, negative "
                       "inside, float32, indexed [x, y, z]) at the cell centres of an N³ lattice "
                       "over a crop box to a .npy, and the box to a .json beside it.")
    e.add_argument("grid", metavar="GRID", help="sdf.safetensors or an OpenVDB .vdb level set")
    e.add_argument("--dense", type=_int_in(1, MAX_DENSE), required=True, metavar="N",
                   help=f"cells per axis, 1 … {MAX_DENSE} (required, no default)")
    e.add_argument("-o", "--output", metavar="OUT.npy",
                   help="the array; OUT.json gets the box (default: <grid stem>_dense<N>.npy "
                   "beside the grid)")
    e.add_argument("--crop", default="surface", metavar="BOX",
                   help="surface (the cube around the stored band), domain (the whole grid) or "
                   "x0,y0,z0,x1,y1,z1 in world units (default: surface)")
    e.set_defaults(func=cmd_export)
    return p


def main(argv: list[str] | None = None) -> int:
    from sdfbake.pipeline.processes import single_threaded_blas

    single_threaded_blas()  # before anything imports numpy; inherited by every stage process
    args = build_parser().parse_args(argv)
    args.verbose = getattr(args, "verbose", False)
    args.quiet = getattr(args, "quiet", False) and not args.verbose
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except BakeError as exc:
        print(f"sdfbake: error: {exc}", file=sys.stderr)
        return 2
    except (UsageError, ConfigError, ValueError, OSError) as exc:
        # Errors a user can act on; everything from the stages already names its file.
        print(f"sdfbake: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
