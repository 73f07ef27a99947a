# SLURM through snakemake-executor-plugin-slurm (installed with sdfbake).
#   sdfbake bake meshes.txt -o /scratch/out --snakemake-args --profile configs/profiles/slurm
# Each mesh's stages form one group ("mesh"); group-components bundles 200 meshes into one
# cluster job, so a batch of thousands is tens of jobs, not one tiny job per mesh per stage.
executor: slurm
jobs: 100
keep-going: true
rerun-incomplete: true
latency-wait: 60
group-components:
  - mesh=200
default-resources:
  slurm_partition: "default"
  mem_mb: 4000
  runtime: 120
