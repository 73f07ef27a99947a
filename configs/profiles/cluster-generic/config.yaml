# Any scheduler with a submit command (snakemake-executor-plugin-cluster-generic).
# Replace the submit command with your scheduler's (qsub, bsub, sbatch ...); the job script
# is the last argument. Jobs share nothing but files, so any executor can run them.
executor: cluster-generic
cluster-generic-submit-cmd: "bash"
jobs: 8
keep-going: true
rerun-incomplete: true
latency-wait: 30
group-components:
  - mesh=50
