"""Turntable cost of the shading options: ambient occlusion and anti-aliasing, per mesh.

Bakes four shipped meshes (pymeshlab's bunny, cow, bone; pyvista's nut) at 256³ with the
product's repair, sdf and tile stages (cached under bench/results/cache/), then traces a 36-frame
512² turntable (the framed cameras of ``render_turntable``) with the frustum tracer, 2 threads,
in four shadings — AO off/on × samples 1/4 — and, as the peer, the bounding-sphere orbit the
turntable used before each frame was framed on the surface (``camera.orbit``: the object
is smaller in the frame, so fewer pixels hit it). Configurations are timed in alternating
rounds (best of --repeats), so a slow spell of the machine hits all of them. Then the whole
stage, ``render_turntable`` on the grid file as the stage runs it (loaded, framed and traced
with fresh per-brick tables each time; 2 tracer threads, 2 encoder threads), with no image
output, each output alone, the default outputs and all of them: the cost of each output is its
run's seconds less the no-output run's. Each stage run also reports the CPU seconds the process
spent in it (all threads, ``getrusage``) and the core's clock probed just before it
(clock_probe.py): at 2 cores, a stage of C CPU seconds takes at least C / 2 s of wall. Last, the
EXR codecs on the bunny's frames (all channels float32, and RGB/N half + Z float + queries
float): write time and bytes.
Writes bench/results/turntable.json and bench/results/turntable.md.

    .venv/bin/python bench/bench_turntable.py [--resolution 256] [--repeats 3]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import platform
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
TMP = HERE / "results" / "cache"
MESHES = [("pymeshlab", "tests/sample_meshes/bunny.obj"), ("pymeshlab", "tests/sample_meshes/cow.obj"),
          ("pymeshlab", "tests/sample_meshes/bone.ply"), ("pyvista", "examples/nut.ply")]
STAGE_OUTPUTS = [("no images", ()), ("png", ("png",)), ("exr", ("exr",)), ("sheet", ("sheet",)),
                 ("gif", ("gif",)), ("heatmap", ("heatmap",)),
                 ("default", ("png", "sheet", "gif", "heatmap")),
                 ("all", ("png", "exr", "sheet", "gif", "heatmap"))]
PLAIN = "default outputs, AO off, 1 sample"  # the stage without the default shading's AO and AA
AO_ONLY = "default outputs, AO on, 1 sample"  # the stage without the default shading's AA
SHADINGS = [("AO off, 1 sample", False, 1), ("AO on, 1 sample", True, 1),
            ("AO off, 4 samples", False, 4), ("AO on, 4 samples (default)", True, 4)]


def shipped(package: str, rel: str) -> Path:
    spec = importlib.util.find_spec(package)
    return Path(next(iter(spec.submodule_search_locations))) / rel


def baked(package: str, rel: str, n: int) -> Path:
    """The repaired mesh's grid at resolution n (cached)."""
    from sdfbake.pipeline.config import RepairConfig, SdfConfig
    from sdfbake.pipeline.meshio import load_mesh
    from sdfbake.pipeline.repair import repair
    from sdfbake.pipeline.sdf import compute_sdf
    from sdfbake.pipeline.tile import quantize, write_grid

    out = TMP / f"turntable_{Path(rel).stem}_{n}.safetensors"
    if not out.exists():
        TMP.mkdir(parents=True, exist_ok=True)
        V, F = load_mesh(shipped(package, rel))
        Vc, Fc, rep = repair(V, F, RepairConfig(tetwild=False))
        tensors, meta, _ = quantize(compute_sdf(Vc, Fc, SdfConfig(resolution=n)), 8,
                                    np.asarray(rep.world_from_canonical))
        write_grid(out, tensors, meta)
    return out


def trace_all(grid, cams, ao: bool, samples: int) -> dict:
    from sdfbake.renderer.turntable import render

    t0 = time.perf_counter()
    hits = aa = queries = 0
    for cam in cams:
        r = render(grid, cam, ao=ao, samples=samples, threads=2)
        hits += r.stats["hits"]
        aa += r.stats["aa_pixels"]
        queries += r.stats["frustum_queries"] + r.stats["pixel_queries"] + r.stats["aa_queries"]
    return {"seconds": time.perf_counter() - t0, "hit_pixels": hits, "aa_pixels": aa, "queries": queries}


def exr_codecs(grid, cfg, frames: int = 8) -> list[dict]:
    """Write time per frame (one thread) and bytes per frame of each EXR codec, float32 or mixed
    half/float channels, on ``frames`` framed views of ``grid``; and the largest error of Z."""
    import OpenImageIO as oiio

    from sdfbake.renderer.camera import framed_orbit
    from sdfbake.renderer.turntable import EXR_CHANNELS, render, surface_hull

    cams = framed_orbit(surface_hull(grid), frames, cfg.elevation, cfg.fov, cfg.size)
    pix = []
    for cam in cams:
        r = render(grid, cam, ao=True, samples=4)
        pix.append(np.concatenate([r.rgb, r.depth[..., None], r.normal, r.queries[..., None].astype(np.float32)],
                                  axis=-1).astype(np.float32))
    rows = []
    path = str(TMP / "codec.exr")
    for mixed in (False, True):
        for codec in ("none", "rle", "zip", "zips", "piz", "dwaa"):
            t0 = time.perf_counter()
            size = 0
            for p in pix:
                spec = oiio.ImageSpec(cfg.size, cfg.size, len(EXR_CHANNELS), oiio.FLOAT)
                spec.channelnames = EXR_CHANNELS
                if mixed:
                    spec.channelformats = (oiio.HALF,) * 3 + (oiio.FLOAT,) + (oiio.HALF,) * 3 + (oiio.FLOAT,)
                spec.attribute("compression", codec)
                out = oiio.ImageOutput.create(path)
                out.open(path, spec)
                out.write_image(p)
                out.close()
                size += os.path.getsize(path)
            seconds = (time.perf_counter() - t0) / len(pix)
            inp = oiio.ImageInput.open(path)
            back = inp.read_image(oiio.FLOAT)
            inp.close()
            z, z0 = back[..., 3], pix[-1][..., 3]
            fin = np.isfinite(z0)
            rows.append({"codec": codec, "channels": "RGB, N half; Z, queries float" if mixed else "all float",
                         "ms_per_frame": 1e3 * seconds, "mib_per_frame": size / len(pix) / 2**20,
                         "z_max_error": float(np.abs(z[fin] - z0[fin]).max())})
    os.unlink(path)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--stage-repeats", type=int, default=2)
    args = ap.parse_args()

    from clock_probe import ClockProbe, cpu_seconds  # bench/ is the script's folder, so on sys.path

    from sdfbake import load_grid
    from sdfbake.pipeline.config import RenderConfig
    from sdfbake.renderer.camera import framed_orbit, orbit
    from sdfbake.renderer.turntable import FRAME_FILL, render_turntable, stored_bounds, surface_hull

    cfg = RenderConfig()
    import scipy.spatial  # noqa: F401 (Qhull's import is a process's, not the framing's: a chain job has it)
    probe = ClockProbe()

    rows = []
    for package, rel in MESHES:
        name = Path(rel).stem
        grid_path = baked(package, rel, args.resolution)
        grid = load_grid(grid_path)
        t0 = time.perf_counter()
        hull = surface_hull(grid)
        framed = framed_orbit(hull, cfg.frames, cfg.elevation, cfg.fov, cfg.size, FRAME_FILL)
        framing_s = time.perf_counter() - t0
        lo, hi = stored_bounds(grid)
        sphere_orbit = orbit(0.5 * (lo + hi), float(0.5 * np.linalg.norm(hi - lo)), cfg.frames, cfg.elevation,
                          cfg.fov, cfg.size)
        configs = [(label, framed, ao, s) for label, ao, s in SHADINGS]
        configs.append(("bounding-sphere orbit, AO on, 1 sample", sphere_orbit, True, 1))
        best: dict[str, dict] = {}
        trace_all(grid, framed[:2], True, 4)  # warm-up: tables, caches
        for _ in range(args.repeats):
            for label, cams, ao, s in configs:
                r = trace_all(grid, cams, ao, s)
                if label not in best or r["seconds"] < best[label]["seconds"]:
                    best[label] = r
        stage: dict[str, float] = {}
        stage_cpu: dict[str, float] = {}  # of the best round
        stage_ghz: dict[str, float | None] = {}
        stage_cfgs = [(label, replace(cfg, outputs=outputs)) for label, outputs in STAGE_OUTPUTS]
        stage_cfgs.append((PLAIN, replace(cfg, ambient_occlusion=False, samples=1)))
        stage_cfgs.append((AO_ONLY, replace(cfg, samples=1)))
        for _ in range(args.stage_repeats):  # alternating rounds, best of each
            for label, stage_cfg in stage_cfgs:
                out = TMP / f"turntable_{name}"
                shutil.rmtree(out, ignore_errors=True)
                ghz = probe.ghz()
                c0, t0 = cpu_seconds(), time.perf_counter()
                render_turntable(grid_path, out, stage_cfg, threads=2)  # from the file, as the stage runs
                wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
                if wall < stage.get(label, math.inf):
                    stage[label], stage_cpu[label], stage_ghz[label] = wall, cpu, ghz
                shutil.rmtree(out, ignore_errors=True)
        rows.append({"mesh": name, "resolution": args.resolution, "framing_seconds": framing_s,
                     "configs": best, "stage_seconds": stage, "stage_cpu_seconds": stage_cpu,
                     "stage_ghz": stage_ghz})
        print(f"{name}: " + ", ".join(f"{k}: {v['seconds']:.2f} s" for k, v in best.items())
              + "; stage " + ", ".join(f"{k} {v:.2f} s" for k, v in stage.items()), flush=True)

    exr = exr_codecs(load_grid(baked(*MESHES[0], args.resolution)), cfg)
    result = {"exr": exr, "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                          "python": sys.version.split()[0]},
              "frames": cfg.frames, "size": cfg.size, "threads": 2, "repeats": args.repeats,
              "stage_repeats": args.stage_repeats, "meshes": rows}
    (HERE / "results" / "turntable.json").write_text(json.dumps(result, indent=1) + "\n")
    (HERE / "results" / "turntable.md").write_text(markdown(result))


def markdown(result: dict) -> str:
    labels = [label for label, _, _ in SHADINGS] + ["bounding-sphere orbit, AO on, 1 sample"]
    lines = [f"{result['frames']} frames of {result['size']}², frustum tracer, {result['threads']} threads, "
             f"best of {result['repeats']} alternating rounds; tracing seconds for the whole turntable "
             "(the Python call per frame, images returned). AA pixels: share of surface pixels "
             "given four samples.", "",
             "| mesh | " + " | ".join(labels) + " | AA pixels | AO + AA cost |",
             "|---|" + "---|" * (len(labels) + 2)]
    for row in result["meshes"]:
        c = row["configs"]
        base = c[labels[0]]["seconds"]
        default = c[labels[3]]
        cells = [f"{c[k]['seconds']:.2f} s" for k in labels]
        lines.append(f"| {row['mesh']} {row['resolution']}³ | " + " | ".join(cells)
                     + f" | {default['aa_pixels'] / max(default['hit_pixels'], 1):.1%}"
                     + f" | ×{default['seconds'] / base:.2f} |")
    lines += ["", "The whole stage (`render_turntable` on the grid file, as the stage runs it; default "
              "shading: AO on, 4 samples), seconds, best of "
              f"{result.get('stage_repeats', 1)} alternating rounds; each output's cost is its run less the "
              "run without images. Last two columns: the default outputs with AO off and one sample, and "
              "with AO on and one sample (no anti-aliasing).", "",
              "| mesh | " + " | ".join(label for label, _ in STAGE_OUTPUTS) + f" | {PLAIN} | {AO_ONLY} |",
              "|---|" + "---|" * (len(STAGE_OUTPUTS) + 2)]
    for row in result["meshes"]:
        st = row["stage_seconds"]
        base = st["no images"]
        cells = [f"{base:.2f}"] + [f"{st[k]:.2f} ({st[k] - base:+.2f})" for k, _ in STAGE_OUTPUTS[1:]]
        cells += [f"{st[k]:.2f}" if k in st else "–" for k in (PLAIN, AO_ONLY)]
        lines.append(f"| {row['mesh']} | " + " | ".join(cells) + " |")
    if all("stage_cpu_seconds" in row for row in result["meshes"]):
        lines += ["", "CPU seconds of those best runs (the process, all threads) and the core's clock just "
                  "before each: at 2 cores a stage of C CPU seconds takes at least C / 2 s, so 1.0 s "
                  "allows 2.0 CPU seconds.", "",
                  f"| mesh | no images | default | {PLAIN} | {AO_ONLY} | cores busy (default) "
                  "| clock GHz (default) |", "|---|---|---|---|---|---|---|"]
        for row in result["meshes"]:
            cpu, wall, ghz = row["stage_cpu_seconds"], row["stage_seconds"], row["stage_ghz"]
            clock = f"{ghz['default']:.2f}" if ghz.get("default") else "–"
            others = " | ".join(f"{cpu[k]:.2f}" if k in cpu else "–" for k in (PLAIN, AO_ONLY))
            lines.append(f"| {row['mesh']} | {cpu['no images']:.2f} | {cpu['default']:.2f} | {others} | "
                         f"{cpu['default'] / wall['default']:.2f} of 2 | {clock} |")
    lines += ["", "Framing (surface hull + 36 fitted cameras) per mesh: "
              + ", ".join(f"{r['mesh']} {1e3 * r['framing_seconds']:.0f} ms" for r in result["meshes"]) + ".",
              "", f"EXR codecs, {result['size']}² frames of the bunny, eight channels, one thread:", "",
              "| codec | channels | ms per frame | MiB per frame | Z max error |", "|---|---|---|---|---|"]
    for e in result["exr"]:
        lines.append(f"| {e['codec']} | {e['channels']} | {e['ms_per_frame']:.0f} | {e['mib_per_frame']:.2f} | "
                     f"{e['z_max_error']:.1e} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
