"""Where the recipes' training data comes from: the local collector, or Ray workers.

``algo.collector=local`` (the default) is TorchRL's :class:`~torchrl.collectors.Collector` over
the learner's own batched env. ``algo.collector=ray`` runs ``ray.num_workers`` Ray actors
(:class:`CollectorWorker`), each holding its own batched env (``env.num_envs`` copies, seeds
``seed + k * env.num_envs, ...`` for worker ``k``), a copy of the policy and a local TorchRL
``Collector``. Every iteration each worker collects ``frames_per_batch / num_workers`` frames,
the learner concatenates the batches along the copies, updates, and broadcasts the new weights
to every worker (one ``ray.put``, acknowledged with the version and a fingerprint of the
weights, so a worker can never collect with stale or different weights unnoticed).

Ray actors each holding a batched env rather than ``torchrl.collectors.distributed.RayCollector``:
the C2T reward's statistics and lambda schedule live in each worker's env and must follow the
learner's frame count and episode returns every iteration, which a plain actor method can do
(:class:`RemoteRewardMix`); the worker side is still TorchRL's own ``Collector``. (Ray's actor
API as documented for Ray 2.x: ``ray.remote(num_cpus=...)(cls)``, ``ray.put``, ``ray.get``.)

With Ray, each worker keeps its own running normalisation statistics of the reward streams
(as separate machines would); a checkpoint stores worker 0's, and a resumed run starts every
worker from them.

The cluster: ``ray.address=null`` (default) starts a local Ray instance for the run on
127.0.0.1 with ``ray.num_cpus`` CPUs (default: one per worker) and stops it at the end;
``ray.address=auto`` (or ``host:port``) joins a running cluster, whose nodes must have c2t
installed. An already initialised Ray (``ray.init`` called by the caller) is used as it is.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from c2t_env.errors import C2TError

#: The values of ``algo.collector``.
COLLECTORS = ("local", "ray")


class CollectorError(C2TError, ValueError):
    """A collector option the recipe cannot use (the message names the key)."""


def collector_workers(cfg: DictConfig) -> int:
    """Collecting workers of ``cfg`` (``ray.num_workers`` with Ray, else 1).

    Raises:
        CollectorError: An unknown ``algo.collector`` or a ``ray.num_workers`` below 1.
    """
    kind = cfg.algo.get("collector", "local")
    if kind not in COLLECTORS:
        raise CollectorError(f"algo.collector must be one of {', '.join(COLLECTORS)}, got {kind!r}")
    if kind == "local":
        return 1
    workers = int(cfg.ray.num_workers)
    if workers < 1:
        raise CollectorError(f"ray.num_workers must be >= 1, got {workers}")
    return workers


def make_collector(
    cfg: DictConfig, env, policy, *, frames_per_batch: int, total_frames: int, wrapper
):
    """The collector of ``cfg.algo.collector`` and the reward-mix handle the trainer drives.

    Args:
        cfg: The composed recipe config.
        env: The learner's TorchRL env (collected from with ``local``; with ``ray`` only its
            specs were used to build ``policy``).
        policy: The learner's policy; its weights are what the collector acts with.
        frames_per_batch: Frames per iteration, all workers together (a multiple of the
            workers, see :func:`collector_workers`).
        total_frames: Frames to collect in all.
        wrapper: The learner's reward mix (``lam``, ``set_progress``, ``report_return``,
            ``state_dict``) or None.

    Returns:
        ``(collector, wrapper)``: an iterable of batches with ``update_policy_weights_()`` and
        ``shutdown()``, and the object to drive the reward schedule through (with Ray a
        :class:`RemoteRewardMix` that forwards to every worker).
    """
    workers = collector_workers(cfg)
    if cfg.algo.get("collector", "local") == "local":
        from torchrl.collectors import Collector

        collector = Collector(
            env,
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            reset_at_each_iter=True,
            auto_register_policy_transforms=False,
        )
        return collector, wrapper
    if frames_per_batch % workers:
        raise CollectorError(
            f"frames per iteration ({frames_per_batch}) must split evenly over "
            f"ray.num_workers={workers}"
        )
    collector = RayCollection(
        cfg, policy, frames_per_batch=frames_per_batch, total_frames=total_frames, wrapper=wrapper
    )
    return collector, (RemoteRewardMix(wrapper, collector) if wrapper is not None else None)


def collector_metrics(collector) -> dict[str, float]:
    """Per-iteration metrics of the collector (``ray/*`` with Ray; none for the local one)."""
    return collector.metrics() if isinstance(collector, RayCollection) else {}


def weights_fingerprint(state: dict[str, torch.Tensor]) -> str:
    """A SHA-1 of a state dict's names, shapes and exact values (equal iff the weights are)."""
    digest = hashlib.sha1()
    for name, tensor in state.items():
        t = tensor.detach().cpu().contiguous()
        digest.update(f"{name}:{tuple(t.shape)}:{t.dtype}".encode())
        digest.update(t.numpy().tobytes())
    return digest.hexdigest()


def _policy_state(policy) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().clone() for k, v in policy.state_dict().items()}


class CollectorWorker:
    """One Ray worker: a batched env, a policy copy and a TorchRL ``Collector`` over them.

    Args:
        cfg: The recipe config as a plain dict (``OmegaConf.to_container``).
        seed: The seed of the worker's first env copy (it also seeds the worker's torch).
        frames_per_batch: Frames this worker collects per call of :meth:`collect`.
        total_frames: The run's total frames (the reward schedule's budget).
        wrapper_state: The reward mix's state to start from (or None).
    """

    def __init__(
        self,
        cfg: dict,
        seed: int,
        frames_per_batch: int,
        total_frames: int,
        wrapper_state: dict | None,
    ) -> None:
        from torchrl.collectors import Collector

        from recipes.mappo import make_env, make_policy, seed_everything

        conf = OmegaConf.create(cfg)
        torch.set_num_threads(int(conf.experiment.threads))
        seed_everything(seed)
        self.env, self.wrapper = make_env(conf, seed=seed, total_frames=total_frames)
        if self.wrapper is not None and wrapper_state is not None:
            self.wrapper.load_state_dict(wrapper_state)
        self.policy = make_policy(self.env, conf.algo)
        self.version = -1  # no weights received yet
        self.collector = Collector(
            self.env,
            self.policy,
            frames_per_batch=frames_per_batch,
            total_frames=-1,
            reset_at_each_iter=True,
            auto_register_policy_transforms=False,
        )
        self._batches = iter(self.collector)

    def set_weights(self, state: dict[str, torch.Tensor], version: int) -> tuple[int, str]:
        """Load the learner's weights of ``version``; returns ``(version, fingerprint)``."""
        self.policy.load_state_dict(state)
        self.version = int(version)
        return self.version, weights_fingerprint(_policy_state(self.policy))

    def collect(self, returns: list[float], progress: int | None):
        """Apply the learner's episode returns and frame count to the reward schedule, then
        collect one batch; returns ``(batch, version of the weights it was collected with)``."""
        if self.wrapper is not None:
            for ret in returns:
                self.wrapper.report_return(ret)
            if progress is not None:
                self.wrapper.set_progress(progress)
        return next(self._batches), self.version

    def wrapper_state(self) -> dict | None:
        """The reward mix's state (statistics and schedule), for a checkpoint."""
        return self.wrapper.state_dict() if self.wrapper is not None else None

    def load_wrapper_state(self, state: dict) -> None:
        """Restore :meth:`wrapper_state`'s output."""
        if self.wrapper is not None:
            self.wrapper.load_state_dict(state)

    def shutdown(self) -> None:
        """Stop the worker's collector."""
        self.collector.shutdown()


def _start_ray(ray_cfg: DictConfig, workers: int) -> bool:
    """Connect to or start Ray; returns whether this run started it (and so stops it)."""
    import ray

    if ray.is_initialized():
        return False
    # the workers import the recipes from this checkout, as the driver does
    root = str(Path(__file__).resolve().parents[1])
    path = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)
    runtime_env = {"env_vars": {"PYTHONPATH": path}}
    if ray_cfg.address:
        ray.init(address=str(ray_cfg.address), runtime_env=runtime_env, log_to_driver=False)
    else:
        # Ray runs its workers at niceness 15 by default; here they are the run's own
        # collectors, which the learner waits for: give them the learner's priority
        os.environ.setdefault("RAY_worker_niceness", "0")
        ray.init(
            num_cpus=int(ray_cfg.num_cpus if ray_cfg.num_cpus is not None else workers),
            include_dashboard=False,
            _node_ip_address="127.0.0.1",
            runtime_env=runtime_env,
            log_to_driver=False,
        )
    return True


class RayCollection:
    """Synchronous collection by ``ray.num_workers`` :class:`CollectorWorker` actors.

    Iterating yields each iteration's batch (the workers' batches concatenated along the env
    copies: ``[workers * env.num_envs, steps]``) until ``total_frames``;
    :meth:`update_policy_weights_` broadcasts the learner's weights as a new version.
    """

    def __init__(
        self, cfg: DictConfig, policy, *, frames_per_batch: int, total_frames: int, wrapper
    ) -> None:
        try:
            import ray
        except ImportError:
            raise CollectorError(
                "algo.collector=ray needs Ray: pip install -e '.[cluster]'"
            ) from None
        self._ray = ray
        workers = collector_workers(cfg)
        self._owns_ray = _start_ray(cfg.ray, workers)
        self.policy = policy
        self.total_frames = int(total_frames)
        self.frames = 0
        self.version = 0
        self._pending_returns: list[float] = []
        self._progress: int | None = None
        self._acks: list[tuple[int, str]] = []
        plain = OmegaConf.to_container(cfg, resolve=True)
        state = wrapper.state_dict() if wrapper is not None else None
        actor = ray.remote(num_cpus=float(cfg.ray.cpus_per_worker))(CollectorWorker)
        seed, copies = int(cfg.experiment.seed), int(cfg.env.num_envs)
        per_worker = frames_per_batch // workers
        self.workers = [
            actor.remote(plain, seed + k * copies, per_worker, self.total_frames, state)
            for k in range(workers)
        ]
        try:
            self._broadcast()  # also waits for the workers to start (and raises their errors)
        except BaseException:
            self.shutdown()
            raise

    def _broadcast(self) -> None:
        weights = _policy_state(self.policy)
        ref = self._ray.put(weights)
        self._acks = self._ray.get([w.set_weights.remote(ref, self.version) for w in self.workers])
        want = weights_fingerprint(weights)
        for k, (version, fingerprint) in enumerate(self._acks):
            if version != self.version or fingerprint != want:
                raise CollectorError(
                    f"ray worker {k} holds weights version {version} ({fingerprint[:8]}), "
                    f"expected the learner's version {self.version} ({want[:8]})"
                )

    def __iter__(self):
        while self.frames < self.total_frames:
            returns, self._pending_returns = self._pending_returns, []
            refs = [w.collect.remote(returns, self._progress) for w in self.workers]
            results = self._ray.get(refs)
            for k, (_, version) in enumerate(results):
                if version != self.version:
                    raise CollectorError(
                        f"ray worker {k} collected with weights version {version}, "
                        f"expected {self.version}"
                    )
            batches = [batch for batch, _ in results]
            batch = (
                torch.cat(batches, dim=0) if batches[0].ndim > 1 else torch.stack(batches, dim=0)
            )
            self.frames += batch.numel()
            yield batch

    def update_policy_weights_(self) -> None:
        """Broadcast the learner's current weights to every worker as the next version."""
        self.version += 1
        self._broadcast()

    def worker_versions(self) -> list[int]:
        """The weights version each worker acknowledged last."""
        return [version for version, _ in self._acks]

    def metrics(self) -> dict[str, float]:
        """``ray/policy_version`` (the learner's) and the lowest and highest worker versions."""
        versions = self.worker_versions()
        return {
            "ray/policy_version": float(self.version),
            "ray/worker_version_min": float(min(versions)),
            "ray/worker_version_max": float(max(versions)),
            "ray/workers": float(len(self.workers)),
        }

    def shutdown(self) -> None:
        """Stop the workers (and the Ray instance this run started)."""
        ray = self._ray
        try:
            ray.get([w.shutdown.remote() for w in self.workers])
        except ray.exceptions.RayError:
            pass  # a worker that failed to start or died has nothing left to stop
        finally:
            for w in self.workers:
                ray.kill(w)
            self.workers = []
            if self._owns_ray:
                ray.shutdown()


class RemoteRewardMix:
    """The learner's reward-mix handle with Ray: its own :class:`RewardMix` for ``lam`` (the
    schedule depends only on frames and returns, so it equals the workers'), every call
    forwarded to the workers at their next collection, and the statistics read from worker 0."""

    def __init__(self, local, collection: RayCollection) -> None:
        self.local = local
        self.collection = collection

    @property
    def lam(self) -> float:
        """The current lambda(t)."""
        return self.local.lam

    def set_progress(self, frames: int) -> None:
        """Set the training progress here and, before their next batch, in every worker."""
        self.local.set_progress(frames)
        self.collection._progress = int(frames)

    def report_return(self, episode_return: float) -> None:
        """Report a finished episode's external return here and to every worker."""
        self.local.report_return(episode_return)
        self.collection._pending_returns.append(float(episode_return))

    def state_dict(self) -> dict[str, Any]:
        """Worker 0's statistics and schedule (the workers' schedules are the same)."""
        ray = self.collection._ray
        return ray.get(self.collection.workers[0].wrapper_state.remote())

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state here and in every worker."""
        self.local.load_state_dict(state)
        ray = self.collection._ray
        ray.get([w.load_wrapper_state.remote(state) for w in self.collection.workers])
