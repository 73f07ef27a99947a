"""One contact sheet of the demo set, for a human look: ``bench/results/gallery.png``.

    .venv/bin/python bench/gallery.py [RESULTS] [--bake [--resolution N] [-j JOBS]] [-o OUT.png]

``RESULTS`` (default ``results/``) is a folder that ``make demo`` or ``sdfbake bake --config
configs/default.yaml -o RESULTS`` produced. The meshes are the config's inputs (``--config``,
default ``configs/default.yaml``), named as the bake names them. ``--bake`` first runs that bake
into ``RESULTS`` (Snakemake redoes only what is missing); without it, a mesh that is not there
gets a row saying so. Per mesh, one row:

- the mesh's name, status and numbers (N, worst silhouette IoU, the largest AO change);
- a turntable frame (the turntable's own camera, frame ``len // 8``: a three-quarter view) by
  :func:`sdfbake.renderer.turntable.render` with AO off, and the same with AO on;
- the validation panel's first view with its column titles and colour bar
  (``validation/panel.png``);
- the inspector's screenshot (:func:`sdfbake.pipeline.inspector.inspect`, rendered off-screen).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
ROW_PX = 320  # every picture in a row is scaled to this height
LABEL_PX = 230  # width of the name column
GAP = 6
HEADER_PX = 30
HEADINGS = ("mesh", "turntable frame, AO off", "AO on", "validation (first view)", "inspector screenshot")

log = logging.getLogger("gallery")


def font(size: int) -> ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError, ImportError):
        return ImageFont.load_default()


def mesh_names(config: Path) -> list[str]:
    """The result-folder names of the config's inputs, as ``sdfbake bake`` gives them."""
    from sdfbake.pipeline.config import load_config
    from sdfbake.pipeline.sources import resolve_inputs

    cfg = load_config(config)
    return [s.name for s in resolve_inputs(list(cfg.inputs), base=config.resolve().parent)]


def bake(results: Path, config: Path, resolution: int | None, jobs: int) -> None:
    cmd = [sys.executable, "-m", "sdfbake.pipeline.cli", "bake", "--config", str(config), "-o", str(results),
           "-j", str(jobs)]
    if resolution:
        cmd += ["--resolution", str(resolution)]
    log.info("baking: %s", " ".join(cmd))
    proc = subprocess.run(cmd, check=False)
    if proc.returncode > 1:  # 1: some meshes invalid, which the sheet shows
        log.warning("the bake exited with %d: some meshes failed; their rows say so", proc.returncode)


def fit_height(img: np.ndarray | Image.Image, height: int = ROW_PX) -> Image.Image:
    im = img if isinstance(img, Image.Image) else Image.fromarray(img)
    im = im.convert("RGB")
    return im.resize((max(1, round(im.width * height / im.height)), height), Image.LANCZOS)


def placeholder(text: str, width: int = ROW_PX, height: int = ROW_PX) -> Image.Image:
    im = Image.new("RGB", (width, height), (235, 235, 235))
    ImageDraw.Draw(im).multiline_text((width / 2, height / 2), text, fill=(120, 120, 120), font=font(14),
                                      anchor="mm", align="center")
    return im


def turntable_pair(mesh_dir: Path) -> tuple[Image.Image, Image.Image, float]:
    """The three-quarter turntable frame with AO off and on, and the largest change AO makes
    to a hit pixel's RGB (0..1)."""
    from sdfbake.pipeline.grid import load_grid
    from sdfbake.pipeline.validate import cameras_from_render_json
    from sdfbake.renderer.turntable import render

    cams = cameras_from_render_json(json.loads((mesh_dir / "turntable" / "render.json").read_text()))
    cam = dataclasses.replace(cams[len(cams) // 8], width=ROW_PX, height=ROW_PX)
    grid = load_grid(mesh_dir / "sdf.safetensors")
    off, on = render(grid, cam, ao=False, rgb8=True), render(grid, cam, ao=True, rgb8=True)
    hit = off.mask.astype(bool)
    change = float(np.abs(on.rgb[hit] - off.rgb[hit]).max()) if hit.any() else 0.0
    return Image.fromarray(off.rgb8), Image.fromarray(on.rgb8), change


def panel_first_view(path: Path) -> Image.Image:
    """The panel's title strip, first row of frames and colour-bar strip (the turntable's frames
    are square, so a cell is a third of the panel's width less the gaps)."""
    from sdfbake.pipeline.validate import PANEL_GAP, PANEL_SCALE_PX, PANEL_TITLE_PX

    panel = np.asarray(Image.open(path).convert("RGB"))
    cell = (panel.shape[1] - 2 * PANEL_GAP) // 3
    if PANEL_TITLE_PX + cell + PANEL_SCALE_PX > panel.shape[0]:
        return fit_height(panel)
    first = np.vstack([panel[:PANEL_TITLE_PX + cell], panel[-PANEL_SCALE_PX:]])
    return fit_height(first)


def inspector_shot(mesh_dir: Path, tmp: Path) -> Image.Image:
    from sdfbake.pipeline.inspector import inspect

    return fit_height(Image.open(inspect(mesh_dir, screenshot=tmp / f"{mesh_dir.name}.png")))


def describe(name: str, mesh_dir: Path, ao_change: float | None) -> str:
    from sdfbake.pipeline.workflow import read_json

    lines = [name]
    v = read_json(mesh_dir / "validation.json") or {}
    err = read_json(mesh_dir / "error.json")
    bake_info = read_json(mesh_dir / "bake.json") or {}
    if err:
        lines.append(f"failed in {err.get('stage', '?')}")
    elif v:
        lines.append("valid" if v.get("passed") else "invalid")
    if bake_info.get("resolution"):
        lines.append(f"N = {bake_info['resolution']}")
    if v.get("iou_min") is not None:
        lines.append(f"IoU min {v['iou_min']:.4f}")
    if v.get("depth_p99_voxels") is not None:
        lines.append(f"depth p99 {v['depth_p99_voxels']:.3g} vox")
    if ao_change is not None:
        lines.append(f"AO changes up to {ao_change:.2f}")
    return "\n".join(lines)


def mesh_row(name: str, mesh_dir: Path, tmp: Path) -> list[Image.Image]:
    """The row's pictures after the label (the label comes last: it reports the AO change)."""
    cells: list[Image.Image] = []
    ao_change = None
    if (mesh_dir / "sdf.safetensors").is_file() and (mesh_dir / "turntable" / "render.json").is_file():
        off, on, ao_change = turntable_pair(mesh_dir)
        cells += [off, on]
    else:
        cells += [placeholder("no grid or turntable\n(bake it: --bake)")] * 2
    panel = mesh_dir / "validation" / "panel.png"
    cells.append(panel_first_view(panel) if panel.is_file() else placeholder("no validation panel", 2 * ROW_PX))
    if (mesh_dir / "sdf.safetensors").is_file():
        cells.append(inspector_shot(mesh_dir, tmp))
    else:
        cells.append(placeholder("nothing to inspect", ROW_PX * 4 // 3))
    label = Image.new("RGB", (LABEL_PX, ROW_PX), (255, 255, 255))
    ImageDraw.Draw(label).multiline_text((10, 10), describe(name, mesh_dir, ao_change), fill=(0, 0, 0),
                                         font=font(16), spacing=6)
    return [label, *cells]


def sheet(rows: list[list[Image.Image]]) -> Image.Image:
    """Rows of cells, columns as wide as their widest cell, a heading strip on top."""
    n_cols = max(len(r) for r in rows)
    widths = [max(r[c].width for r in rows if c < len(r)) for c in range(n_cols)]
    width = sum(widths) + GAP * (n_cols + 1)
    height = HEADER_PX + len(rows) * (ROW_PX + GAP) + GAP
    out = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(out)
    x = GAP
    for c, w in enumerate(widths):
        draw.text((x + 4, HEADER_PX / 2), HEADINGS[c] if c < len(HEADINGS) else "", fill=(0, 0, 0),
                  font=font(16), anchor="lm")
        x += w + GAP
    y = HEADER_PX
    for r in rows:
        x = GAP
        for c, cell in enumerate(r):
            out.paste(cell, (x, y))
            x += widths[c] + GAP
        y += ROW_PX + GAP
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("results", nargs="?", type=Path, default=ROOT / "results", help="the results folder")
    p.add_argument("--config", type=Path, default=ROOT / "configs" / "default.yaml")
    p.add_argument("--bake", action="store_true", help="bake the config's meshes into RESULTS first")
    p.add_argument("--resolution", type=int, help="with --bake: override sdf.resolution")
    p.add_argument("-j", "--jobs", type=int, default=2, help="with --bake: cores for Snakemake")
    p.add_argument("-o", "--output", type=Path, default=HERE / "results" / "gallery.png")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")

    if args.bake:
        bake(args.results, args.config, args.resolution, args.jobs)
    names = mesh_names(args.config)
    missing = [n for n in names if not (args.results / n).is_dir()]
    if missing:
        log.warning("not in %s: %s (rerun with --bake)", args.results, ", ".join(missing))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            log.info("%s", name)
            rows.append(mesh_row(name, args.results / name, Path(tmp)))
    from sdfbake.pipeline.atomic import atomic_path

    with atomic_path(args.output, suffix=".png") as tmp_png:
        sheet(rows).save(tmp_png, format="PNG", optimize=False)
    log.info("gallery: %d meshes → %s", len(rows), args.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
