# Runs as Ray tasks on a Ray cluster (hydra-ray-launcher, the `raylauncher` extra: it pins
# cloudpickle<3 and brings boto3, so it is not installed by `make test`):
#   ray start --head --num-cpus=16            # once, on the head node (workers: ray start --address=...)
#   python -m recipes.mappo -m hydra/launcher=ray hydra.launcher.ray.init.address=auto experiment.seed=0,1,2,3,4
# The keys are those of the plugin's RayLauncherConf; written out in full so that the config
# composes whether or not the plugin is installed.
_target_: hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher
ray:
  init:  # keyword arguments of ray.init()
    address: null  # null: start a local Ray instance; auto or ray://host:10001: join a cluster
  remote:  # keyword arguments of ray.remote() for each run
    num_cpus: 2  # cores reserved per run
