# sdfbake workflow: repair → exact signed distance → quantize & tile → turntable → validate
# (and, with samples.enabled, training samples beside the turntable).
# `snakemake -c2` here bakes configs/default.yaml; `sdfbake bake` runs this same file.
from pathlib import Path

import sdfbake.pipeline
from snakemake.utils import min_version, validate

min_version("8.0")

PIPELINE = Path(sdfbake.pipeline.__file__).resolve().parent
if not config and Path("configs/default.yaml").exists():

    configfile: "configs/default.yaml"


validate(config, str(PIPELINE / "schema.yaml"))


include: str(PIPELINE / "rules" / "common.smk")


if SHARDED:  # large batches: one job per shard of meshes

    include: str(PIPELINE / "rules" / "shard.smk")

elif JOBS == "chain":  # local runs: one job per mesh, its stages in one warm process

    include: str(PIPELINE / "rules" / "chain.smk")

else:  # clusters: one job per mesh and stage, each with its own resources

    include: str(PIPELINE / "rules" / "repair.smk")
    include: str(PIPELINE / "rules" / "sdf.smk")
    include: str(PIPELINE / "rules" / "tile.smk")
    include: str(PIPELINE / "rules" / "samples.smk")
    include: str(PIPELINE / "rules" / "turntable.smk")
    include: str(PIPELINE / "rules" / "validate.smk")


rule all:
    input:
        final_targets(),
    default_target: True


onsuccess:
    finish_batch()


onerror:
    finish_batch()
