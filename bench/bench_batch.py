"""Batch throughput: the demo set and generated meshes through the whole chain, on 2 cores.

1. `sdfbake bake --config configs/default.yaml -j 2` (the demo: 10 shipped meshes, 256³, the
   demo's turntable and validation) into a fresh folder: wall seconds, meshes per minute, and per
   mesh the seconds each stage reports itself (repair.json/bake.json, render.json,
   validation.json).
2. The same chain on generated icospheres of growing face counts (1.3 k – 82 k faces).
3. Each demo mesh alone through its chain job as `sdfbake bake` runs it (a fork of the bake's
   warm server, `sdfbake.pipeline.forkserver`; 2 threads), one at a time, timed from outside,
   best of 2 rounds: the median demo mesh's wall.
4. The overhead of the stages' processes, every job layout on the bunny: its chain as
   `sdfbake bake` runs it (a fork of the warm server) and as plain `snakemake` runs it
   (`python -m sdfbake.pipeline.stages chain ...` in a process of its own), each stage a
   supervised fork of the chain; and its five stages one by one as a cluster's jobs run them
   (`batch.jobs: stage`: `python -m sdfbake.pipeline.stages STAGE ...`, a supervisor and its
   stage process each), timed from outside; overhead = that wall less the seconds the stages
   report. The demo is also baked once with `batch.jobs: stage`, for the ratio.

Writes bench/results/batch.json, batch.md and batch.png (stacked bars: where each mesh's time
goes, with the chain job's overhead).

    .venv/bin/python bench/bench_batch.py [--jobs 2] [--keep results]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
STAGES = ["repair", "sdf", "tile", "turntable", "validate"]
SDFBAKE = [sys.executable, "-c", "from sdfbake.pipeline.cli import main; raise SystemExit(main())"]


def stage_seconds(d: Path) -> dict[str, float]:
    """The seconds each stage of a mesh folder reports itself (0 for a stage not run yet)."""
    def read(name: str) -> dict:
        p = d / name
        return json.loads(p.read_text()) if p.exists() else {}

    repair, sdf, bake = read("repair.json"), read("sdf.json"), read("bake.json")
    render, val = read("turntable/render.json"), read("validation.json")
    s = bake.get("seconds", {})
    return {"repair": float(repair.get("report", {}).get("timings", {}).get("total_s") or 0.0),
            "sdf": float(sdf.get("seconds") or 0.0),
            "tile": float(s.get("tile") or 0.0) + float(s.get("vdb") or 0.0),
            "turntable": float(render.get("total_seconds") or 0.0), "validate": float(val.get("seconds") or 0.0)}


def bake(inputs: list[str], out: Path, jobs: int, config: Path | None = None) -> float:
    cmd = [*SDFBAKE, "bake", *inputs, "-o", str(out), "-j", str(jobs), "-q"]
    if config is not None:
        cmd[len(SDFBAKE) + 1:len(SDFBAKE) + 1] = ["--config", str(config)]
    t0 = time.perf_counter()
    rc = subprocess.run(cmd, cwd=ROOT).returncode
    if rc > 1:
        raise SystemExit(f"bench_batch: the bake failed (exit {rc}): {' '.join(cmd)}")
    return time.perf_counter() - t0


def per_mesh(out: Path) -> list[dict]:
    rows = []
    for d in sorted(p for p in out.iterdir() if (p / "bake.json").exists()):
        faces = json.loads((d / "repair.json").read_text()).get("report", {}).get("after", {}).get("faces")
        val = json.loads((d / "validation.json").read_text()) if (d / "validation.json").exists() else {}
        rows.append({"mesh": d.name, "faces": faces, "seconds": stage_seconds(d), "passed": val.get("passed")})
    return rows


def warm_server(work: Path) -> Any:
    """A fork server as ``sdfbake bake`` starts one (every stage's imports), once it is ready:
    in a bake it warms up while the engine builds its job graph."""
    from sdfbake.pipeline import forkserver

    log = work / "forkserver.log"
    server = forkserver.start(STAGES, log)
    deadline = time.monotonic() + 60
    while "fork server ready" not in (log.read_text() if log.exists() else ""):
        if time.monotonic() > deadline or server.proc.poll() is not None:
            server.stop()
            raise SystemExit(f"bench_batch: the fork server did not start; see {log}")
        time.sleep(0.05)
    return server


def chain_job(path: str, d: Path, config: Path, env: dict[str, str]) -> dict[str, float]:
    """One mesh's chain job (``python -m sdfbake.pipeline.stages chain``, 2 threads), timed from
    outside: its wall, the seconds its stages report, and the difference."""
    d.mkdir(parents=True)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "sdfbake.pipeline.stages", "chain", "--src", path, "--out-dir",
                    str(d), "--config", str(config), "--threads", "2"],
                   check=False, cwd=ROOT, capture_output=True, env={**os.environ, **env})
    wall = time.perf_counter() - t0
    own = sum(stage_seconds(d).values())
    return {"wall": wall, "own": own, "overhead": wall - own}


def chain_config(work: Path) -> Path:
    import yaml

    from sdfbake.pipeline.config import load_config

    p = work / "chain-config.yaml"
    p.write_text(yaml.safe_dump(load_config(ROOT / "configs" / "default.yaml").to_dict()))
    return p


def demo_chains(demo: Path, work: Path, rounds: int = 2) -> list[dict]:
    """Each demo mesh alone through its whole chain, as ``sdfbake bake`` runs a mesh's job (a
    fork of the warm server, 2 threads), one mesh at a time, timed from outside; the best of
    ``rounds`` rounds over the meshes (each from an empty folder)."""
    import csv

    config = chain_config(work)
    meshes = [(r["name"], r["source"]) for r in csv.DictReader(open(demo / "summary.csv", encoding="utf-8"))]
    best: dict[str, dict] = {}
    with warm_server(work) as server:
        for k in range(rounds):
            for name, src in meshes:
                t = chain_job(src, work / "alone" / f"{k}" / name, config, server.env)
                if name not in best or t["wall"] < best[name]["wall"]:
                    best[name] = {"mesh": name, **t}
    return [best[name] for name, _ in meshes]


def stage_overhead(src: str, work: Path) -> dict[str, dict[str, float]]:
    """One mesh's stages run as each job layout runs them, timed from outside: ``chain_served``
    (a fork of the bake's warm server, as ``sdfbake bake`` runs it) and ``chain`` (the job's own
    warm process, as plain ``snakemake`` runs it; forked stages either way), best of 2
    alternating rounds; and each stage (a supervisor and a fresh stage process)."""
    from sdfbake.pipeline.config import load_config
    from sdfbake.pipeline.freshness import stage_section
    from sdfbake.pipeline.sources import resolve_inputs

    cfg = load_config(ROOT / "configs" / "default.yaml").to_dict()
    path = str(next(iter(resolve_inputs([src]))).path)
    config = chain_config(work)
    out: dict[str, dict[str, float]] = {}
    with warm_server(work) as server:  # best of 2 alternating rounds, each from an empty folder
        for k in range(2):
            for key, env in (("chain_served", server.env), ("chain", {})):
                t = chain_job(path, work / key / f"{k}", config, env)
                if key not in out or t["wall"] < out[key]["wall"]:
                    out[key] = t
    d = work / "one"
    d.mkdir(parents=True)
    sections = {"repair": "repair", "sdf": "sdf", "tile": "tile", "turntable": "render", "validate": "validate"}
    for stage in STAGES:
        cmd = [sys.executable, "-m", "sdfbake.pipeline.stages", stage, "--src", path, "--out-dir", str(d),
               "--cfg", json.dumps(stage_section(cfg, sections[stage])), "--threads", "2",
               "--timeout-s", "3600", "--mem-mb", "0"]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=ROOT, capture_output=True)
        wall = time.perf_counter() - t0
        own = stage_seconds(d)[stage]
        out[stage] = {"wall": wall, "own": own, "overhead": wall - own}
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "pass"], check=True)
    out["python_start"] = {"wall": time.perf_counter() - t0}
    return out


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["demo"]["meshes"] + result["generated"]["meshes"]
    # each demo mesh's own served-job overhead (alone, 2 threads); the bunny's for the icospheres
    alone = {r["mesh"]: r["overhead"] for r in result["demo"].get("alone", [])}
    bunny = result["overhead"]["chain_served"]["overhead"]
    overhead = np.array([alone.get(r["mesh"], bunny) for r in rows])
    names = [r["mesh"] for r in rows]
    fig, ax = plt.subplots(figsize=(11, 4.8), dpi=110)
    bottom = np.zeros(len(rows))
    colours = ["#4C72B0", "#DD8452", "#55A868", "#C44E52", "#8172B3", "#999999"]
    for stage, c in zip([*STAGES, "overhead"], colours, strict=True):
        vals = overhead if stage == "overhead" else np.array([r["seconds"][stage] for r in rows])
        ax.bar(names, vals, bottom=bottom, color=c, label=stage if stage != "overhead" else
               "the job's start, forks, mesh loads (its served chain job alone; icospheres: the bunny's)")
        bottom += vals
    ax.set_ylabel("seconds a mesh (batch: 1 core a job)")
    ax.set_title(f"Where a mesh's time goes: demo set and icospheres, 256³; demo wall "
                 f"{result['demo']['wall_seconds']:.0f} s for {len(result['demo']['meshes'])} meshes")
    ax.tick_params(axis="x", rotation=60, labelsize=8)
    ax.legend(fontsize=8, ncol=3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def markdown(result: dict) -> str:
    demo, gen, ov = result["demo"], result["generated"], result["overhead"]
    lines = [f"`sdfbake bake --config configs/default.yaml -j {result['jobs']}` from an empty folder: "
             f"**{demo['wall_seconds']:.1f} s** wall for {len(demo['meshes'])} meshes "
             f"({60 * len(demo['meshes']) / demo['wall_seconds']:.1f} meshes a minute; one chain job a mesh); "
             f"with `batch.jobs: stage` (one job a mesh and stage) {demo['wall_seconds_stage_jobs']:.1f} s "
             f"in the same run ({demo['wall_seconds_stage_jobs'] / demo['wall_seconds']:.2f}×). "
             f"Median mesh {demo['median_chain_seconds']:.2f} s through its stages "
             f"(their own seconds, summed).", "",
             "| mesh | faces | repair | sdf | tile | turntable | validate | sum | validation |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in demo["meshes"] + gen["meshes"]:
        s = r["seconds"]
        lines.append(f"| {r['mesh']} | {r['faces']} | " + " | ".join(f"{s[k]:.2f}" for k in STAGES)
                     + f" | {sum(s.values()):.2f} | {'pass' if r['passed'] else 'fail'} |")
    lines += ["", f"Generated icospheres: {gen['wall_seconds']:.1f} s wall for {len(gen['meshes'])} meshes.", "",
              "Each demo mesh alone through its whole chain, as `sdfbake bake` runs a mesh's job (a fork "
              "of the warm server, 2 threads), one at a time, timed from outside, best of 2 rounds; "
              "overhead = the wall less "
              "the seconds the stages report (the job's start, the forks, what the reports leave out, such "
              "as the repair stage's mesh load):", "",
              "| mesh | wall | the stages' own seconds | overhead |", "|---|---|---|---|"]
    for r in demo["alone"]:
        lines.append(f"| {r['mesh']} | {r['wall']:.2f} | {r['own']:.2f} | {r['overhead']:.2f} |")
    lines += ["", f"Median demo mesh through its chain job: **{demo['median_alone_wall']:.2f} s**.", "",
              "The bunny's stages as each job layout runs them, timed from outside (2 threads; the two "
              "chains best of 2 alternating rounds):", "",
              "| job | wall | the stages' own seconds | overhead |", "|---|---|---|---|"]
    for key, what in (("chain_served", "chain, a fork of the bake's warm server (`sdfbake bake`)"),
                      ("chain", "chain, its own warm process (plain `snakemake`)")):
        c = ov[key]
        lines.append(f"| {what} | {c['wall']:.2f} | {c['own']:.2f} | {c['overhead']:.2f} |")
    c = ov["chain_served"]
    for stage in STAGES:
        o = ov[stage]
        lines.append(f"| {stage} (its own supervisor and process) | {o['wall']:.2f} | {o['own']:.2f} | {o['overhead']:.2f} |")
    total = sum(ov[s]["overhead"] for s in STAGES)
    ghz = result.get("clock_ghz", {})
    if all(ghz.get(k) for k in ("start", "after_demo", "end")):
        lines += ["", f"The core's clock (`bench/clock_probe.py`) read {ghz['start']:.2f} GHz before the demo, "
                  f"{ghz['after_demo']:.2f} GHz after it and {ghz['end']:.2f} GHz at the end of the run."]
    lines += ["", f"Overhead of one mesh's stages: {c['overhead']:.1f} s in a served chain job, "
              f"{ov['chain']['overhead']:.1f} s in a chain job of its own, {total:.1f} s as five "
              f"stage jobs (a bare `python -c pass`: {ov['python_start']['wall']:.2f} s). "
              "![where the time goes](bench/results/batch.png)"]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--keep", type=Path, help="keep the demo's results folder here (e.g. for bench/gallery.py)")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT / "tests"))
    from clock_probe import ClockProbe  # bench/ is the script's folder, so on sys.path
    from meshes import icosphere

    from sdfbake.pipeline.meshio import save_ply

    probe = ClockProbe()
    clock = {"start": probe.ghz()}
    work = Path(tempfile.mkdtemp(prefix="bench_batch_"))
    try:
        wall = bake([], work / "demo", args.jobs, ROOT / "configs" / "default.yaml")
        clock["after_demo"] = probe.ghz()
        demo_rows = per_mesh(work / "demo")
        alone = demo_chains(work / "demo", work)
        stage_jobs = work / "stage-jobs.yaml"
        stage_jobs.write_text((ROOT / "configs" / "default.yaml").read_text() + "\nbatch: {jobs: stage}\n")
        wall_stage_jobs = bake([], work / "demo-stage-jobs", args.jobs, stage_jobs)
        gen_dir = work / "meshes"
        gen_dir.mkdir()
        for k in (3, 4, 5, 6):
            V, F = icosphere(k)
            save_ply(gen_dir / f"icosphere_{len(F)}.ply", V, F)
        gen_wall = bake([str(gen_dir)], work / "gen", args.jobs, ROOT / "configs" / "default.yaml")
        gen_rows = sorted(per_mesh(work / "gen"), key=lambda r: r["faces"] or 0)
        overhead = stage_overhead("pkg:pymeshlab/tests/sample_meshes/bunny.obj", work)
        clock["end"] = probe.ghz()
        if args.keep:
            shutil.rmtree(args.keep, ignore_errors=True)
            shutil.move(str(work / "demo"), str(args.keep))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    result = {
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()},
        "jobs": args.jobs,
        "clock_ghz": clock,
        "demo": {"wall_seconds": wall, "wall_seconds_stage_jobs": wall_stage_jobs, "meshes": demo_rows,
                 "median_chain_seconds": float(np.median([sum(r["seconds"].values()) for r in demo_rows])),
                 "alone": alone, "median_alone_wall": float(np.median([r["wall"] for r in alone]))},
        "generated": {"wall_seconds": gen_wall, "meshes": gen_rows},
        "overhead": overhead,
    }
    (HERE / "results" / "batch.json").write_text(json.dumps(result, indent=1) + "\n")
    plot(result, HERE / "results" / "batch.png")
    (HERE / "results" / "batch.md").write_text(markdown(result))
    print(markdown(result))


if __name__ == "__main__":
    main()
