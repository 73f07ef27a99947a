"""Time to DAG for large manifests: a dry run of the workflow on 10k and 100k meshes.

The manifest names files that need not exist (a dry run reads none). Sharded (the default
above batch.auto_shard_above meshes) and, for 10k, one job per mesh and stage (`batch.jobs: stage`,
the cluster layout) for comparison.
Results: bench/results/dag.json and bench/results/dag.md.

    .venv/bin/python bench/bench_dag.py
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
SNAKEFILE = HERE.parent / "Snakefile"


def dry_run(n: int, shard_size: int, tmp: Path) -> dict:
    manifest = tmp / f"m{n}.txt"
    manifest.write_text("".join(f"/data/meshes/m{i:06d}.obj\n" for i in range(n)))
    cfg = tmp / f"c{n}_{shard_size}.yaml"
    cfg.write_text(f"inputs: [{manifest}]\noutput: out{n}_{shard_size}\n"
                   f"batch: {{shard_size: {shard_size}, auto_shard_above: 500, jobs: stage}}\n")
    cmd = [sys.executable, "-m", "snakemake", "-s", str(SNAKEFILE), "--configfile", str(cfg),
           "-n", "-c2", "--quiet", "all"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-2000:])
    # five stages per mesh (repair, sdf, tile, turntable, validate) plus the "all" target
    jobs = (n + shard_size - 1) // shard_size + 1 if shard_size > 1 else 5 * n + 1
    return {"meshes": n, "shard_size": shard_size, "jobs": jobs, "seconds": seconds}


def main() -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        rows = [dry_run(10_000, 200, Path(tmp)), dry_run(100_000, 200, Path(tmp)),
                dry_run(10_000, 1, Path(tmp))]
    (RESULTS / "dag.json").write_text(json.dumps({"runs": rows, "target_10k_s": 30}, indent=2) + "\n")
    lines = ["| meshes | meshes per job | jobs | dry run (parse + DAG) s |", "|---|---|---|---|"]
    lines += [f"| {r['meshes']} | {r['shard_size']} | {r['jobs']} | {r['seconds']:.1f} |" for r in rows]
    (RESULTS / "dag.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
