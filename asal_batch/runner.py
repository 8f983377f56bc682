"""Run batches of installation episodes and collect one outcome row per episode.

Flow of one batch: sample the episode parameters (jit) -> approach and search
through the batch's camera sensor (by default the statistical model, jitted with
exact kinematics) -> per-episode physics fields (host, numpy) -> grasp sequences
with physics (one jit around the whole batch for MJX; the C engine for the native
plant) -> outcome rows. Batches have a fixed size (the last one is padded), so a
study compiles once per batch shape.

The camera sensor is an object with the small :class:`Sensor` interface: the
statistical :class:`NoiseSensor` here, or the rendered sensor of
:mod:`asal_batch.vision.sensor`, which plugs in from outside (this module
imports nothing from :mod:`asal_batch.vision`).
"""

from __future__ import annotations

import functools
from typing import Protocol

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as PS

from asal_batch import constants as C
from asal_batch.compile_cache import enable_compile_cache
from asal_batch.episode import (SCENARIO_NAMES, EpisodeConfig, EpisodeParams, build_install_table, episode_keys,
                                sample_batch, sample_batch_from_latent)
from asal_batch.latent import latent_dim
from asal_batch.guidance import procedure as P
from asal_batch.limit_state import limit_state_columns
from asal_batch.plants import batch_model as bm
from asal_batch.plants import grasp as G
from asal_batch.plants import native as NV
from asal_batch.sensing import NoiseModelParams

IN = C.INCH


#: Name of the device-mesh axis that a batch's episodes are split along.
BATCH_AXIS = "episodes"


@functools.lru_cache(maxsize=1)
def batch_mesh() -> Mesh:
    """All local JAX devices on one mesh axis (:data:`BATCH_AXIS`), fixed per process.

    On a CPU these are the host devices :mod:`asal_batch` asks XLA for (one per core
    it may use, unless ``XLA_FLAGS`` says otherwise); on a GPU machine, its GPUs.
    """
    return Mesh(np.array(jax.local_devices()), (BATCH_AXIS,))


def device_count() -> int:
    """Devices a batch is split across (the size of :func:`batch_mesh`)."""
    return int(batch_mesh().size)


def device_batch(n: int) -> int:
    """``n`` rounded up to a multiple of :func:`device_count` (every device runs as many episodes)."""
    d = device_count()
    return d * -(-n // d)


def to_devices(tree):
    """Put a batched pytree (host arrays, leading batch axis) on the devices, split along
    the batch axis as the batch functions take it (so that they copy nothing on entry).
    A batch the device count does not divide goes to the default device."""
    leaves = jax.tree.leaves(tree)
    if device_count() > 1 and leaves and np.shape(leaves[0])[0] % device_count() == 0:
        return jax.device_put(tree, NamedSharding(batch_mesh(), PS(BATCH_AXIS)))
    return jax.tree.map(jnp.asarray, tree)


class ShardedBatchFunction:
    """A batch function jitted once per shape and split across :func:`batch_mesh`.

    ``fn(*replicated, *batched)`` is written for a whole batch (vmapped inside);
    under :func:`jax.shard_map` every device runs it on its own slice of the
    batched arguments' leading axis, and the replicated ones (install table,
    configuration, camera-model parameters, scalars) go to every device whole.
    Episodes never interact, so nothing is communicated, and an episode's result
    does not depend on the device it ran on. A batch that the device count does
    not divide is padded (its last episode repeated) and the padding dropped from
    the result; the runner pads its batches beforehand, so this fallback is for
    direct callers.
    """

    def __init__(self, fn, n_replicated: int):
        """Args:
            fn: ``fn(*replicated, *batched)`` -> batched pytree.
            n_replicated: How many leading arguments are replicated.
        """
        self.n_replicated = n_replicated
        mesh = batch_mesh()

        def split(*args):
            specs = (PS(),) * n_replicated + (PS(BATCH_AXIS),) * (len(args) - n_replicated)
            # check_vma off: the per-device program has no collectives to check, and the
            # MJX solver's while loops mix replicated and per-device carries.
            return jax.shard_map(fn, mesh=mesh, in_specs=specs, out_specs=PS(BATCH_AXIS),
                                 check_vma=False)(*args)

        # One device: the plain jit of the whole batch, no mesh. (A mesh of one device
        # compiles an SPMD program; with jax 0.9.2, fresh-clone suite runs with the
        # mesh crashed inside the persistent cache's executable write, three times.)
        self._jit = jax.jit(split) if mesh.size > 1 else jax.jit(fn)

    def __call__(self, *args):
        """Run on a batch; see the class docstring."""
        rep, bat = args[:self.n_replicated], args[self.n_replicated:]
        n = int(np.shape(jax.tree.leaves(bat)[0])[0])
        size = device_batch(n)
        if size != n:
            bat = _pad(bat, size)
        out = self._jit(*rep, *bat)
        return out if size == n else jax.tree.map(lambda x: x[:n], out)

    def _cache_size(self) -> int:
        """Compiled shapes so far (``jax.jit``'s count)."""
        return self._jit._cache_size()


@functools.lru_cache(maxsize=1)
def batch_functions() -> dict:
    """The jitted batch functions, compiled once per process and batch shape.

    Configuration and camera-model parameters are traced arguments, so every
    study point of a batch shape shares one compile. Each batch is split across
    all local devices (:class:`ShardedBatchFunction`).

    Returns:
        ``{"sample": ..., "approach": ..., "grasp_mjx": ...}``, callables whose
        ``_cache_size()`` counts the compiles.
    """
    # Before the first compile: a later process with the same shapes loads them from disk.
    enable_compile_cache()

    def approach_batch(table, knobs, nparams, params):
        def one(p):
            row = jax.tree.map(lambda x: x[p.install], table)
            return P.approach(knobs, nparams, row, p)
        return jax.vmap(one)(params)

    return {
        "sample": ShardedBatchFunction(lambda table, knobs, seed, point, inst, eps:
                                       sample_batch(knobs, table, seed, point, inst, eps), 4),
        "approach": ShardedBatchFunction(approach_batch, 3),
        "grasp_mjx": ShardedBatchFunction(lambda table, knobs, params, ap, fields:
                                          G.run_grasp_mjx(knobs, table, params, ap, fields), 2),
    }


class Sensor(Protocol):
    """A camera sensor: what the controller sees during a batch's approach and search.

    Attributes:
        retries_subset: An operator retry re-runs only the aborted episodes (True)
            or the whole batch (False).
        grasp_batch: The grasp batch after this sensor's approach is padded to a
            multiple of this size (one grasp compile for every batch and retry
            subset); None: the batch goes to the grasp as it is.

    A sensor may also have ``retry_batch`` (int): its retry subsets are padded to
    :func:`retry_shape` of it before the approach, so that a jitted sensor
    compiles a few retry shapes rather than one per subset size.
    """

    retries_subset: bool
    grasp_batch: int | None

    def approach(self, runner: Runner, cfg: EpisodeConfig, params: EpisodeParams, seed: int, point: int,
                 attempt: int) -> P.ApproachState:
        """Approach and search of a batch of episodes.

        Args:
            runner: The :class:`Runner` (install table, camera-model parameters, plan).
            cfg: Study-point configuration.
            params: Batched episode parameters.
            seed: Study seed.
            point: Study point index.
            attempt: Attempt number (0 first; a retry draws fresh sensor noise).

        Returns:
            The batched final :class:`~asal_batch.guidance.procedure.ApproachState`.
        """
        ...


#: Smallest shape of an operator retry batch of a jitted sensor. An operator retry
#: (paper §6) re-runs only the episodes that need it, padded to this many: at the
#: paper baseline about 1 episode in 700 is retried, so a 1024-episode batch has one
#: or two and 32 holds them all. choice: 32, a multiple of any host device count up
#: to 32 and small beside the batch (about 3 % of its time at 1024); the padding
#: repeats the last retried episode.
RETRY_BATCH = 32


def retry_shape(n: int, batch: int, base: int = RETRY_BATCH) -> int:
    """Padded size of a retry of ``n`` episodes out of a batch of ``batch``.

    The smallest ``base * 2**k`` that holds ``n``, or the batch's own size when that
    is no bigger: doubling keeps the number of compiled retry shapes logarithmic in
    the batch size (32, 64, 128, ... for a study whose episodes abort often), and a
    retry of most of a batch reuses the batch's own compile.

    Args:
        n: Episodes to retry (>= 1).
        batch: Episodes of the batch they come from.
        base: The smallest retry shape.

    Returns:
        The padded retry size, at least ``n``.
    """
    size = base
    while size < n:
        size *= 2
    return batch if size >= batch else size


class NoiseSensor:
    """The statistical camera model (:mod:`asal_batch.sensing`), jitted over the whole batch."""

    #: Retries run only the retried episodes, padded (``retry_batch``) to a few fixed shapes.
    retries_subset = True
    grasp_batch = None
    #: A retry subset is padded before the approach with :func:`retry_shape` of this
    #: base (a jitted sensor compiles once per shape; a sensor without the attribute
    #: gets its subset unpadded).
    retry_batch = RETRY_BATCH

    def approach(self, runner: Runner, cfg: EpisodeConfig, params: EpisodeParams, seed: int, point: int,
                 attempt: int = 0) -> P.ApproachState:
        """See :meth:`Sensor.approach` (the noise draws come from the episode keys in ``params``)."""
        return batch_functions()["approach"](runner.table, cfg.knobs(), runner.noise_params, params)


#: The default sensor of :meth:`Runner.run_batch`.
NOISE_SENSOR = NoiseSensor()
#: Columns a retry adds to the aborted attempt's values (robot time also gets the return to the VAP).
RETRY_CARRIED_COLUMNS = ("interventions_confirm", "interventions_manual_id", "interventions_assist",
                         "interventions_abort", "search_steps", "approach_steps", "robot_time_s",
                         "collision_stops")
#: Columns a retry keeps the largest of over the attempts.
RETRY_MAX_COLUMNS = ("search_roll_max_deg", "search_yaw_max_deg")


class Runner:
    """Runs episodes of one assembly plan (the install table is built once)."""

    def __init__(self, plan, noise_params: NoiseModelParams | None = None):
        """Args:
            plan: The resolved :class:`~asal_batch.truss.script.AssemblyPlan`.
            noise_params: Camera-model parameters (defaults, or a calibrated file).
        """
        self.plan = plan
        self.table_np = build_install_table(plan)
        # On every device once, rather than copied to them by every batch call.
        self.table = (jax.device_put(self.table_np, NamedSharding(batch_mesh(), PS())) if device_count() > 1
                      else jax.tree.map(jnp.asarray, self.table_np))
        self.noise_params = noise_params or NoiseModelParams()

    def sample(self, cfg: EpisodeConfig, installs: np.ndarray, episodes: np.ndarray, seed: int,
               point: int = 0) -> EpisodeParams:
        """The episodes' drawn parameters (jitted), fixed by (seed, point, episode).

        Args:
            cfg: Study-point configuration.
            installs: Install-table rows, one per episode (int32).
            episodes: Episode indices (int32).
            seed: Study seed.
            point: Study point index.

        Returns:
            Batched :class:`~asal_batch.episode.EpisodeParams`.
        """
        return batch_functions()["sample"](self.table, cfg.knobs(), seed, point, installs, episodes)

    def run_batch(self, cfg: EpisodeConfig, installs: np.ndarray, episodes: np.ndarray, seed: int,
                  point: int = 0, backend: str = "mjx", sensor: Sensor | None = None) -> pd.DataFrame:
        """Run one batch of episodes.

        Args:
            cfg: Study-point configuration.
            installs: Install-table rows, one per episode.
            episodes: Episode indices (the replay key with ``seed`` and ``point``).
            seed: Study seed.
            point: Study point index.
            backend: ``"mjx"`` or ``"mujoco"``.
            sensor: The camera :class:`Sensor`; None: :data:`NOISE_SENSOR`, the
                statistical camera model jitted over the batch
                (:class:`asal_batch.vision.sensor.VisionSensor` renders the images).

        Returns:
            One outcome row per episode.
        """
        if backend not in ("mjx", "mujoco"):
            raise ValueError(f"backend {backend!r} is not one of 'mjx', 'mujoco'")
        sensor = NOISE_SENSOR if sensor is None else sensor
        fns = batch_functions()
        knobs = cfg.knobs()
        installs = np.asarray(installs, np.int32)
        episodes = np.asarray(episodes, np.int32)
        n = len(installs)
        # Every device runs as many episodes: pad once here, drop the padding at the end.
        installs, episodes = _pad((installs, episodes), device_batch(n))
        params = fns["sample"](self.table, knobs, seed, point, installs, episodes)
        return self._run_sampled(cfg, params, seed, point, backend, sensor, n)

    def run_latent_batch(self, cfg: EpisodeConfig, installs: np.ndarray, episodes: np.ndarray, u: np.ndarray,
                         seed: int, point: int = 0, backend: str = "mjx", sensor: Sensor | None = None,
                         keys=None) -> pd.DataFrame:
        """Run one batch of episodes from given latent vectors (:mod:`asal_batch.latent`).

        As :meth:`run_batch`, but every episode-level draw comes from ``u``
        (:func:`asal_batch.episode.sample_episode_from_latent`); the sensor noise,
        the per-move robot repeatability and the operator's retry decisions still
        come from the episode keys, as in :meth:`run_batch` (a rendered sensor seeds
        its image noise from (seed, point, episode, attempt)). With ``u`` from
        :func:`asal_batch.episode.latent_batch` of the same (seed, point, episodes)
        this is :meth:`run_batch` but for float32 rounding: the same uniforms and
        draw decisions, the scaled normals within 1-2 ulp
        (:func:`~asal_batch.episode.sample_episode_from_latent`), which the grasp
        physics carries into the continuous outcome columns (~1e-5 in); the same
        ``u`` always gives the same rows, so store ``u`` (``asal_batch.latent.latent_frame``)
        to replay an episode.

        Args:
            cfg: Study-point configuration.
            installs: Install-table rows, one per episode.
            episodes: Episode indices (with ``seed`` and ``point`` the keys of the
                noise not in ``u``, and the outcome record).
            u: ``(n, latent_dim)`` latent vectors, one per episode.
            seed: Study seed.
            point: Study point index.
            backend: ``"mjx"`` or ``"mujoco"``.
            sensor: The camera :class:`Sensor`; None: :data:`NOISE_SENSOR`.
            keys: ``(n, 2)`` episode keys to use instead of those of (seed, point,
                episodes) (a sampler that redraws the noise with ``u``).

        Returns:
            One outcome row per episode, in the order of ``u``.
        """
        if backend not in ("mjx", "mujoco"):
            raise ValueError(f"backend {backend!r} is not one of 'mjx', 'mujoco'")
        sensor = NOISE_SENSOR if sensor is None else sensor
        installs = np.asarray(installs, np.int32)
        episodes = np.asarray(episodes, np.int32)
        u = np.asarray(u, np.float32)
        d = latent_dim(self.table_np.influence.shape[-1])
        if u.shape != (len(installs), d) or len(episodes) != len(installs):
            raise ValueError(f"u of shape {u.shape} must be (n, {d}) with n = {len(installs)} installs "
                             f"and {len(episodes)} episodes")
        fns = latent_batch_functions()
        keys = fns["keys"](seed, point, episodes) if keys is None else jnp.asarray(keys)
        n = len(installs)
        installs, episodes, u, keys = _pad((installs, episodes, u, keys), device_batch(n))
        params = fns["sample"](self.table, cfg.knobs(), u, keys, installs, episodes)
        return self._run_sampled(cfg, params, seed, point, backend, sensor, n)

    def _run_sampled(self, cfg: EpisodeConfig, params: EpisodeParams, seed: int, point: int, backend: str,
                     sensor: Sensor, n_episodes: int | None = None) -> pd.DataFrame:
        """Approach, grasp and operator retries of already sampled episodes (the part of
        :meth:`run_batch` after its sampling, for :meth:`run_latent_batch`); rows past
        ``n_episodes`` are padding (dropped)."""
        fns = batch_functions()
        knobs = cfg.knobs()
        installs = np.asarray(params.install, np.int32)
        n_episodes = len(installs) if n_episodes is None else n_episodes
        fields = bm.episode_fields(self.table_np, installs, np.asarray(params.groove_offset),
                                   np.asarray(params.ee_roll_stiffness))
        jfields = to_devices(fields)

        retry_base = getattr(sensor, "retry_batch", None)

        def attempt(p, k=0, sel=None):
            f, jf = fields, jfields
            if sel is not None:
                p = jax.tree.map(lambda x: x[sel], p)
                f = {key: v[sel] for key, v in fields.items()}
            n = int(np.asarray(p.install).shape[0])
            if sel is not None:
                if retry_base is not None:
                    size = device_batch(retry_shape(n, len(installs), retry_base))
                    p, f = _pad(p, size), _pad(f, size)
                jf = to_devices(f)
            a = sensor.approach(self, cfg, p, seed, point, k)
            if sensor.grasp_batch is not None:
                size = device_batch(sensor.grasp_batch * -(-n // sensor.grasp_batch))
                p, a, f = (_pad(x, size) for x in (p, a, f))
                jf = to_devices(f)
            if backend == "mjx":
                g = fns["grasp_mjx"](self.table, knobs, p, a, jf)
            else:
                g = NV.run_grasp_native(knobs, self.table, p, a, f, geometry=cfg.capture_geometry())
            return outcome_frame(self.table_np, p, a, g, seed, point).iloc[:n].reset_index(drop=True)

        df = attempt(params).iloc[:n_episodes].copy()
        df["attempts"] = 1
        # The operator retry of run_batch (paper §6), unchanged: fresh sensor noise and
        # fresh operator decisions from the episode key (not from u).
        for k in range(1, int(cfg.max_attempts) if cfg.operator_retry else 1):
            again = (df.failure == "aborted_by_operator").values | \
                ((df.failure == "collision_approach").values & (cfg.collision_recovery == "operator"))
            if not again.any():
                break
            retry = params._replace(key=jax.vmap(lambda kk: jax.random.fold_in(kk, 1000 + k))(params.key))
            fresh = jax.vmap(lambda kk: jax.random.uniform(jax.random.fold_in(kk, 1838), (8,)))
            retry = retry._replace(operator_u=fresh(retry.key))
            sel = np.nonzero(again)[0] if sensor.retries_subset else None
            df2 = attempt(retry, k, sel)
            if sel is not None:
                df2.index = df.index[sel]
            else:
                df2 = df2.iloc[:n_episodes][again]
            _carry_over(df2, df.loc[again], cfg.vap_return_time)
            for c in df.columns:
                df.loc[again, c] = df2[c].values
        return df


@functools.lru_cache(maxsize=1)
def latent_batch_functions() -> dict:
    """The jitted functions of :meth:`Runner.run_latent_batch` (compiled once per batch shape).

    Returns:
        ``{"keys": (seed, point, episodes) -> keys, "sample": (table, knobs, u, keys,
        installs, episodes) -> EpisodeParams}``.
    """
    enable_compile_cache()
    return {
        "keys": jax.jit(episode_keys),
        "sample": jax.jit(lambda table, knobs, u, keys, inst, eps:
                          sample_batch_from_latent(knobs, table, u, keys, inst, eps)),
    }


def _carry_over(df2: pd.DataFrame, prev: pd.DataFrame, back: float) -> None:
    """Fold the earlier attempts' rows ``prev`` into the retry's rows ``df2`` (in place):
    counts and robot time add up (plus ``back``, the return to the VAP), extents keep
    their largest value, attempts count on."""
    for c in RETRY_CARRIED_COLUMNS:
        df2[c] = df2[c] + prev[c] + (back if c == "robot_time_s" else 0)
    for c in RETRY_MAX_COLUMNS:
        df2[c] = np.maximum(df2[c], prev[c])
    df2["attempts"] = prev["attempts"] + 1


def _pad(tree, size: int):
    """Pad every leaf's leading axis to ``size`` by repeating its last entry."""
    def one(x):
        x = np.asarray(x)
        k = size - x.shape[0]
        return x if k <= 0 else np.concatenate([x, np.repeat(x[-1:], k, axis=0)], axis=0)
    return jax.tree.map(one, tree)


def outcome_frame(table, params, ap, gs, seed, point) -> pd.DataFrame:
    """One row per episode from the batched states (host arrays)."""
    a = jax.tree.map(np.asarray, ap)
    g = jax.tree.map(np.asarray, gs)
    p = jax.tree.map(np.asarray, params)
    inst = p.install
    failure = np.where(a.failure != 0, a.failure, g.failure)
    root_failure = failure
    wrong = (a.wrong & a.have & table.has_rec[inst]).any(axis=1)
    # A wrong stored target is the root cause of whatever then went wrong.
    failure = np.where((failure != 0) & wrong, int(P.Failure.WRONG_TARGET), failure)
    success = failure == 0
    err = g.capture_err / IN
    cols = {
        "seed": seed, "point": point, "episode": p.episode, "install": table.number[inst],
        "scenario": np.array(SCENARIO_NAMES)[table.scenario[inst]], "success": success,
        "failure": [P.Failure(int(f)).name.lower() for f in failure],
        "interventions_confirm": a.n_confirm, "interventions_manual_id": a.n_manual_id,
        "interventions_assist": g.n_assist, "interventions_abort": g.n_abort + a.n_collision_abort,
        "search_steps": a.search_steps, "approach_steps": a.approach_steps, "needed_search": a.needed_search,
        "search_found": a.search_found,
        "search_roll_max_deg": np.degrees(a.search_roll_max), "search_yaw_max_deg": np.degrees(a.search_yaw_max),
        "collision_stops": a.n_collision_stop,
        "wrong_target": wrong,
    }
    for s, side in enumerate("lr"):
        for ax, name in enumerate("xyz"):
            cols[f"capture_err_{name}_{side}_in"] = np.where(table.has_rec[inst, s], err[:, s, ax], np.nan)
    for s, side in enumerate("lr"):
        cols[f"misalignment_{side}_deg"] = np.where(table.has_rec[inst, s], g.misalign_deg[:, s], np.nan)
    cols.update({
        "peak_wrist_torque_nm": g.peak_torque, "robot_time_s": a.robot_time + g.robot_time,
        "images": a.n_images, "within_x": a.n_within[:, 0], "within_y": a.n_within[:, 1],
        "within_z": a.n_within[:, 2], "angle_off_5deg": a.n_angle_bad, "in_view": a.n_in_view,
        "id_fail_below_8in": a.id_fail_near, "id_fail_above_8in": a.id_fail_far,
        "collided": a.collided | g.collided,
        # Paper §6, §7: the episode's failed housing lamps (of both housings) and knocked-loose masks.
        "lamps_failed": (p.lamps < 0.5).sum(axis=(1, 2)).astype(np.int32),
        "masks_misaligned": (p.mask_misaligned & table.has_rec[inst]).sum(axis=1).astype(np.int32),
    })
    # How close the episode came to failing (asal_batch.limit_state).
    cols.update(limit_state_columns(root_failure, g.capture_margin, g.joint_margin,
                                    np.minimum(a.min_clearance, g.min_clearance)))
    # Every sampled parameter, flattened.
    for name in ("groove_offset", "target_offset", "fab_bias", "robot_bias", "vap_error", "cam_mount",
                 "axis_tilt", "mask_shift"):
        v = getattr(p, name).reshape(len(inst), -1)
        for j in range(v.shape[1]):
            cols[f"p_{name}_{j}"] = v[:, j]
    cols["p_ee_roll_stiffness"] = p.ee_roll_stiffness
    return pd.DataFrame(cols)


def run_episodes(plan, cfg: EpisodeConfig, installs, episodes_per_install: int, seed: int = 0, point: int = 0,
                 backend: str = "mjx", batch_size: int = 1024, progress=None,
                 runner: Runner | None = None) -> pd.DataFrame:
    """Run ``episodes_per_install`` episodes of each listed install.

    Args:
        plan: The assembly plan.
        cfg: Configuration of the study point.
        installs: Install numbers (1-based).
        episodes_per_install: Episodes per install.
        seed: Study seed.
        point: Study point index.
        backend: ``"mjx"`` or ``"mujoco"``.
        batch_size: Episodes per jitted batch (the last batch is padded).
        progress: Optional callable ``progress(n_done, n_total)``.
        runner: Reuse a :class:`Runner` (its compiled functions are cached per config).

    Returns:
        The outcome table, one row per episode, in (install, episode) order.
    """
    runner = runner or Runner(plan)
    rows = np.array([n - 1 for n in installs], np.int32)
    n = len(rows) * episodes_per_install
    inst = np.repeat(rows, episodes_per_install)
    # Episode indices count over the whole point so each is unique for replay.
    eps = np.arange(n, dtype=np.int32)
    frames = []
    for start in range(0, n, batch_size):
        sl = slice(start, min(start + batch_size, n))
        k = sl.stop - sl.start
        bi = np.pad(inst[sl], (0, batch_size - k), mode="edge") if k < batch_size else inst[sl]
        be = np.pad(eps[sl], (0, batch_size - k), mode="edge") if k < batch_size else eps[sl]
        df = runner.run_batch(cfg, bi, be, seed, point, backend)
        frames.append(df.iloc[:k])
        if progress is not None:
            progress(sl.stop, n)
    return pd.concat(frames, ignore_index=True)
