# SLURM array jobs, one run per job (hydra-submitit-launcher): `-m hydra/launcher=slurm ...`.
# Adapt partition/account/setup to the cluster; any sbatch flag goes in additional_parameters
# (e.g. hydra.launcher.additional_parameters.mail-type=END). Job files, logs and pickles go to
# ${hydra.sweep.dir}/.submitit/<job id>. Exercised locally with hydra/launcher=submitit_local.
defaults:
  - submitit_slurm
timeout_min: 240  # wall time of each run (sbatch --time); the paper config needs ~2 h on jinan_1
cpus_per_task: 4  # cores per run: env.num_envs copies step in one kernel call, so 2-4 suffice
mem_gb: 8  # memory per node (a run takes < 2 GB; the llm judge is not run here)
gpus_per_node: null  # the recipes train on CPU
nodes: 1
tasks_per_node: 1
partition: null  # sbatch --partition (null: the cluster's default)
account: null  # sbatch --account
array_parallelism: 64  # runs of the array at once
max_num_timeout: 0  # requeues on timeout: runs resume from checkpoint.pt with experiment.resume=true
setup:  # shell lines run before the job (activate the environment that has c2t installed)
  - source .venv/bin/activate
