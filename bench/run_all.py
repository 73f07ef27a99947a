"""Run every benchmark, then rebuild BENCHMARKS.md from bench/results/*.md.

    .venv/bin/python bench/run_all.py            # run all, then summarise
    .venv/bin/python bench/run_all.py --summarise-only
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
ROOT = HERE.parent

# (script, results name, section title)
BENCHES = [
    ("bench_bake.py", "bake", "Bake: sdf + tile against OpenVDB's meshToLevelSet"),
    ("bench_exact.py", "exact", "Bake: exactness against libigl"),
    ("bench_render.py", "render", "Tracer: frustum vs per-pixel, and Embree"),
    ("bench_turntable.py", "turntable", "Turntable: shading options and outputs"),
    ("bench_instructions.py", "instructions", "Tracer: instructions per frame, callgrind"),
    ("bench_validate.py", "validate", "Validation cost and the demo"),
    ("bench_batch.py", "batch", "Workflow: batch throughput and per-mesh overhead"),
    ("bench_dag.py", "dag", "Workflow: time to DAG for large manifests"),
    ("bench_hostile.py", "hostile", "Workflow: hostile inputs and how each ended"),
    ("bench_resume.py", "resume", "Workflow: kill and resume"),
    ("bench_repair.py", "repair", "Broken meshes: the winding path, shells, fTetWild"),
    ("bench_samples.py", "samples", "Training samples: throughput and cost"),
]


def _load(name: str) -> dict | None:
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def _verdict(ok: bool) -> str:
    return "met" if ok else "**not met**"


def targets_table() -> list[str]:
    """The product's targets against the measured results (bench/results/*.json), one row each."""
    rows = ["| area | target | measured | |", "|---|---|---|---|"]
    bake, render, val, dag = _load("bake"), _load("render"), _load("validate"), _load("dag")
    exact = _load("exact")
    if bake:
        runs = bake["runs"]
        ratios = [r["ratio_to_openvdb"] for r in runs]
        worst = max(runs, key=lambda r: r["ratio_to_openvdb"])
        rows.append(f"| bake | sdf + tile ≤ 1.0× OpenVDB's meshToLevelSet on every mesh and size (goal 0.5×) "
                    f"| {min(ratios):.2f}–{max(ratios):.2f}× over {len(runs)} cases (worst: {worst['mesh']} "
                    f"{worst['resolution']}³) | {_verdict(max(ratios) <= 1.0)}; goal met on "
                    f"{sum(x <= 0.5 for x in ratios)} of {len(runs)} |")
        bunny512 = [r for r in runs if r["mesh"] == "bunny" and r["resolution"] == 512]
        if bunny512:
            mb = bunny512[0]["peak_rss_mb"]
            rows.append(f"| bake | peak RSS of sdf + tile, bunny 512³ ≤ 500 MB | {mb:.0f} MB | {_verdict(mb <= 500)} |")
        g = bake["growth_512_to_1024"]
        if g:
            rows.append(f"| bake | 512³ → 1024³ time growth ≤ 4.5× | {min(g.values()):.2f}–{max(g.values()):.2f}× "
                        f"| {_verdict(max(g.values()) <= 4.5)} |")
        b = max(r["grid_bytes_per_stored_voxel"] for r in runs)
        over = [f"{r['mesh']} {r['resolution']}³" for r in runs if r["grid_bytes_per_stored_voxel"] > 1.5]
        why = (f" ({', '.join(over)}: few bricks per node share each node's 2 KB of slot maps)" if over else "")
        rows.append(f"| file size | 8-bit file ≤ 1.5 bytes per stored voxel | ≤ {b:.3f}{why} | {_verdict(b <= 1.5)} |")
    if exact:
        rows.append(f"| bake | max \\|native − libigl\\| ≤ 1e-6 of the diagonal over ≥ 1 M band samples on five "
                    f"meshes; no sign disagreement at ≥ 0.5 voxel | {exact['max_error_over_diagonal']:.1e} over "
                    f"{exact['samples']} samples; {exact['sign_disagreements']} disagreements | "
                    f"{_verdict(exact['max_error_over_diagonal'] <= 1e-6 and exact['sign_disagreements'] == 0 and exact['samples'] >= 1_000_000)} |")
    if render:
        big = [c for c in render["cases"] if c["size"] == 1024]
        f1 = [c["modes"]["frustum"]["1"] for c in render["cases"]]
        px = max(m["pixel_queries_per_pixel"] for m in f1)
        rows.append(f"| tracer | pixel-level queries ≤ 3 per pixel | ≤ {px:.2f} (frustum mode) | {_verdict(px <= 3)} |")
        red = ", ".join(f"{c['query_reduction_vs_sphere']:.2f}× ({c['resolution']}³, {c['size']}²)"
                        for c in render["cases"])
        ok = all(c["query_reduction_vs_sphere"] >= 4 for c in render["cases"])
        ok_big = all(c["query_reduction_vs_sphere"] >= 4 for c in big)
        rows.append(f"| tracer | total queries ≥ 4× fewer than per-pixel (plain sphere) tracing | {red} "
                    f"| {_verdict(ok) if ok or not ok_big else 'met at 1024², **not at 512²**'} |")
        def per_cycle(c: dict) -> str:
            """The clock of the best round, and the clock 10 M rays/s needs at its rate per cycle."""
            f = c["modes"]["frustum"]["1"]
            if not f.get("mrays_per_gcycle_per_core"):
                return ""
            return (f", at {f['clock_ghz_at_best']:.2f} GHz: {f['mrays_per_gcycle_per_core']:.2f} M rays per G cycles,"
                    f" 10 M rays/s from {10 / f['mrays_per_gcycle_per_core']:.2f} GHz")

        rays = ", ".join(f"{c['modes']['frustum']['1']['mrays_per_s_per_core']:.2f} ({c['resolution']}³{per_cycle(c)})"
                         for c in big)
        rays += " (Embree on the same machine and rays: " + ", ".join(
            f"{c['embree']['mrays_per_s']:.2f}" for c in big) + "; the rate moves with the machine)"
        ok = all(c["modes"]["frustum"]["1"]["mrays_per_s_per_core"] >= 10 for c in big)
        rows.append(f"| tracer | ≥ 10 M primary rays/s per core at 1024² | {rays} | {_verdict(ok)} |")
        def med(c: dict, threads: str) -> str:
            ratio = c.get("speedup_vs_embree_median_of_rounds", {}).get(threads)
            return f" / {ratio:.2f}×" if ratio is not None else ""

        emb = ", ".join(f"{c['speedup_vs_embree_1_thread']:.2f}×{med(c, '1')} "
                        f"({c['resolution']}³, {c['size']}²)" for c in render["cases"])
        ok = all(c["speedup_vs_embree_1_thread"] > 1 for c in render["cases"])
        n_ok, n_all = sum(c["speedup_vs_embree_1_thread"] > 1 for c in render["cases"]), len(render["cases"])
        verdict = _verdict(ok) if ok else f"**not met** (faster in {n_ok} of {n_all})"
        rows.append(f"| tracer | faster than Embree on the same image (1 thread each; > 1× is faster; best ÷ best "
                    f"/ median of per-round ratios) | {emb} "
                    f"| {verdict} |")
        two = [c for c in render["cases"] if "speedup_vs_embree_2_threads" in c]
        if two:
            emb2 = ", ".join(f"{c['speedup_vs_embree_2_threads']:.2f}×"
                             f"{med(c, '2')} "
                             f"({c['resolution']}³, {c['size']}²)" for c in two)
            ok2 = all(c["speedup_vs_embree_2_threads"] > 1 for c in two)
            rows.append(f"| tracer | (the same, 2 threads each) | {emb2} | {_verdict(ok2) if ok2 else '**not met**'} |")
    tt = _load("turntable")
    if tt:
        st = {m["mesh"]: m["stage_seconds"]["default"] for m in tt["meshes"]}
        # bench_turntable.py's PLAIN and AO_ONLY stage runs
        plain = [m["stage_seconds"][k] for m in tt["meshes"] for k in m["stage_seconds"]
                 if k == "default outputs, AO off, 1 sample"]
        ao_only = [m["stage_seconds"][k] for m in tt["meshes"] for k in m["stage_seconds"]
                   if k == "default outputs, AO on, 1 sample"]
        worst = max(st, key=st.get)
        cpu = [m["stage_cpu_seconds"]["default"] for m in tt["meshes"] if "stage_cpu_seconds" in m]
        rows.append(f"| turntable | the whole stage ({tt['frames']} × {tt['size']}², default shading and outputs) "
                    f"≤ 1.0 s on 2 cores | {min(st.values()):.2f}–{max(st.values()):.2f} s (worst: {worst})"
                    + (f", {min(cpu):.2f}–{max(cpu):.2f} CPU s (1.0 s on 2 cores allows 2.0)" if cpu else "")
                    + (f"; AO off, 1 sample: {min(plain):.2f}–{max(plain):.2f} s" if plain else "")
                    + (f"; AO on, 1 sample: {min(ao_only):.2f}–{max(ao_only):.2f} s" if ao_only else "")
                    + f" | {_verdict(max(st.values()) <= 1.0)} |")
    batch = _load("batch")
    if batch:
        wall, n = batch["demo"]["wall_seconds"], len(batch["demo"]["meshes"])
        rows.append(f"| workflow | `make demo`'s bake ({n} meshes, 256³, full chain) ≤ 40 s wall on 2 cores "
                    f"| {wall:.1f} s | {_verdict(wall <= 40)} |")
        med = batch["demo"]["median_alone_wall"]
        rows.append(f"| workflow | median demo mesh ≤ 3 s through the whole chain | {med:.2f} s: its chain "
                    f"job's wall as `sdfbake bake` runs it (a fork of the warm server, 2 threads), "
                    f"timed from outside | {_verdict(med <= 3)} |")
    if val:
        v = [r["validate_s"] for r in val["runs"]]
        each = ", ".join(f"{r['name']} {r['validate_s']:.2f} s" for r in val["runs"])
        if all("validate_cpu_s" in r for r in val["runs"]):
            each += " (CPU " + ", ".join(f"{r['validate_cpu_s']:.2f}" for r in val["runs"]) + " s; 2.0 allowed)"
        n_ok = sum(x <= 1.0 for x in v)
        verdict = _verdict(True) if n_ok == len(v) else f"**not met** (met on {n_ok} of {len(v)})"
        rows.append(f"| validation | ≤ 1.0 s per typical mesh (36 × 512², 12 compared) | {each} | {verdict} |")
    if val:
        lo, hi = min(r["ratio"] for r in val["runs"]), max(r["ratio"] for r in val["runs"])
        rows.append(f"| validation | validation adds ≤ 50% to bake + render | {100 * lo:.0f}–{100 * hi:.0f}% "
                    f"| {_verdict(hi <= val['target_ratio'])} |")
    if dag:
        r = {(x["meshes"], x["shard_size"]): x["seconds"] for x in dag["runs"]}
        rows.append(f"| workflow | 10k-mesh manifest builds its DAG in ≤ 30 s | {r[(10000, 200)]:.1f} s sharded "
                    f"(100k: {r[(100000, 200)]:.1f} s; one job per mesh and stage, 10k: "
                    f"{r[(10000, 1)]:.0f} s) | {_verdict(r[(10000, 200)] <= 30)} |")
    return rows


def summary_text() -> str:
    """BENCHMARKS.md as generated from bench/INTRO.md and bench/results/*: a pure function of
    those files (tests/test_docs.py checks the committed page against it)."""
    intro = (ROOT / "bench" / "INTRO.md").read_text() if (ROOT / "bench" / "INTRO.md").exists() else ""
    parts = ["# Benchmarks", "", intro.strip(), "", "## Targets at a glance", "",
             "Generated by `bench/run_all.py` from `bench/results/*.json`.", "", *targets_table(), ""]
    for script, name, title in BENCHES:
        md = RESULTS / f"{name}.md"
        parts += [f"## {title}", "", f"`.venv/bin/python bench/{script}` → `bench/results/{name}.json`", ""]
        body = md.read_text().strip() if md.exists() else "_not run yet_"
        # a result page's own title becomes a bold line: one H1 per page
        body = re.sub(r"^# (.+)$", r"**\1**", body, flags=re.M)
        parts += [body, ""]
    return "\n".join(parts).rstrip() + "\n"


def summarise() -> None:
    (ROOT / "BENCHMARKS.md").write_text(summary_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--summarise-only", action="store_true")
    args = ap.parse_args()
    if not args.summarise_only:
        for script, _, _ in BENCHES:
            if (HERE / script).exists():
                print(f"== {script}", flush=True)
                subprocess.run([sys.executable, str(HERE / script)], check=True)
    summarise()


if __name__ == "__main__":
    main()
