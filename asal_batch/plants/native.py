"""The C-engine grasp plant: MuJoCo's threaded rollouts driving the jitted controller.

The same grasp sequences as the MJX plant (:func:`asal_batch.plants.grasp.run_grasp_mjx`),
on the same model (:mod:`asal_batch.plants.batch_model`), with the physics in the C
engine: it is the reference the MJX plant is checked against
(``benchmarks/parity.py``) and what a CPU user runs with ``--backend mujoco``.

* **Controller**: the same JAX functions as the MJX plant's, batched over the
  episodes and jitted once per batch shape at module level (configuration,
  install table and slot index are traced), so no call retraces them
  (:func:`controller_cache_sizes`).
* **Physics**: every episode has its own ``MjModel`` (a copy of the compiled
  template with its episode's fields, :func:`episode_models`) and its state
  between moves; a move steps chunks of the batch's episodes on one worker
  thread per core, each chunk one ``mujoco.rollout`` call per physics substep
  (MuJoCo steps with the GIL released). A call per substep because between
  substeps the robot writes the wrist pose into the free joint and zeroes its
  velocity (the wrist is position controlled, as in the MJX plant), which a
  rollout's controls cannot do. Episodes that are done (a failed approach, a
  failure in an earlier slot) are not stepped: nothing they would report is read.
  The model and the steps are the reference loop's, so are the results, to the
  last bit.
* **Capture**: every finger close is the contact rollout of
  :mod:`asal_batch.plants.capture`, started where its first contact becomes
  possible (``close_fingers(..., from_first_contact=True)``), on the same threads.

:func:`run_grasp_native_loop` is the reference loop this plant replaced (a Python
loop over ``mj_step`` per substep and episode, one template compile per episode,
every close rolled out from its start); it is kept to check the plant against
(``tests/test_native_plant.py``) and to measure it (``benchmarks/native_plant.py``).
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout

from asal_batch import host_device_count
from asal_batch.guidance import procedure as P
from asal_batch.plants import batch_model as bm
from asal_batch.plants import capture_table as T
from asal_batch.plants import grasp as G
from asal_batch.plants.capture import CaptureGeometry, close_fingers

#: Layout of the grasp model's full-physics state vector: time, qpos (nq), qvel (nv).
#: The wrist's free joint is first in both (batch_model.template_xml).
_STATE_QPOS = 1
_WRIST_QPOS = slice(_STATE_QPOS, _STATE_QPOS + 7)
_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS
#: Chunks of a move's episodes per stepping thread. choice: 2; more chunks let a
#: thread whose core is free take over the work of one whose core is busy with
#: other processes, fewer spend less time in Python (which holds the GIL) per step.
ROLLOUT_CHUNKS_PER_THREAD = 2


# The controller steps, jitted once at module level (configuration, table and slot
# index are traced), so repeated runs of a batch shape do not recompile.
@jax.jit
def _native_start(cfg, table, params, ap):
    def one(p, a):
        row = jax.tree.map(lambda x: x[p.install], table)
        r_e = a.r_base @ P.pitch_up(P.aim(a.range_m))
        p0, r0 = P.robot_true_pose(p, a.p_cmd, r_e, jax.random.fold_in(p.key, 21), 0.0)
        return P.grasp_plan(cfg, row, a), P.grasp_init(a), p0, r0
    plan, gs, p0, r0 = jax.vmap(one)(params, ap)
    # The initial grasp state holds weakly typed constants; the state _native_decide
    # returns does not. Made strong here, every slot calls the same compiled functions
    # (one compile per batch shape, not two). The values do not change.
    gs = jax.tree.map(lambda x: jax.lax.convert_element_type(x, x.dtype), gs)
    return plan, gs, p0, r0


@jax.jit
def _native_command(cfg, table, params, plan, gs, k):
    def one(p, pl, g):
        row = jax.tree.map(lambda x: x[p.install], table)
        key = jax.random.split(jax.random.fold_in(p.key, 23), P.GRASP_SLOTS)[k]
        return G._slot_controller(cfg, p, row, pl, g, key)
    return jax.vmap(one)(params, plan, gs)


@jax.jit
def _native_targets(p_prev, r_prev, p_true, r_true):
    return jax.vmap(G.wrist_targets)(p_prev, r_prev, p_true, r_true)


def _native_sense(cfg, table, p, pl, g, o, pt, rt, pp, k):
    """One episode's plant report, its closes and the table's margin at them."""
    row = jax.tree.map(lambda x: x[p.install], table)
    key = jax.random.split(jax.random.fold_in(p.key, 23), P.GRASP_SLOTS)[k]
    sense = G.sense_from(o["xmat_ee"], o["site_xpos"], o["xmat_rec"], o["sensordata"], row, p, pt, rt)
    sense["move_time"] = jnp.linalg.norm(pt - pp) / cfg.speed
    req = P.close_request(cfg, p, pl, row, g, sense, key)
    return row, key, sense, req, T.capture_margin(cfg.capture_radius, req.rel_eff)


@jax.jit
def _native_request(cfg, table, params, plan, gs, obs, p_true, r_true, p_prev, k):
    """The finger pairs that close after this move and the offsets they close at."""
    def one(p, pl, g, o, pt, rt, pp):
        _, _, _, req, _ = _native_sense(cfg, table, p, pl, g, o, pt, rt, pp, k)
        return req.closing & ~(req.absent & ~req.assist_ok), req.rel_eff
    return jax.vmap(one)(params, plan, gs, obs, p_true, r_true, p_prev)


@jax.jit
def _native_decide(cfg, table, params, plan, gs, obs, p_true, r_true, p_prev, k):
    def one(p, pl, g, o, pt, rt, pp):
        row, key, sense, _, margin = _native_sense(cfg, table, p, pl, g, o, pt, rt, pp, k)
        # The physics decided the capture (``o["seated"]``); the table gives its distance to
        # the boundary, signed by the physics so that the limit state agrees with the outcome.
        seated = o["seated"]
        sense["seated"] = seated
        sense["capture_margin"] = jnp.where(seated, jnp.abs(margin),
                                            -jnp.maximum(jnp.abs(margin), G.MIN_MISS_MARGIN))
        g2, capture = P.grasp_after_move(cfg, p, pl, row, g, sense, key)
        g2 = jax.tree.map(lambda new, old: jnp.where(g.done, old, new), g2, g)
        return g2, capture & ~g.done
    return jax.vmap(one)(params, plan, gs, obs, p_true, r_true, p_prev)


#: The jitted controller steps of both native plants, by name.
CONTROLLER_STEPS = {"start": _native_start, "command": _native_command, "targets": _native_targets,
                    "request": _native_request, "decide": _native_decide}


def controller_cache_sizes() -> dict:
    """Compiled variants of each jitted controller step (one per batch shape seen).

    Returns:
        ``{name: count}`` for the steps of :data:`CONTROLLER_STEPS`; a second run of
        a batch shape leaves every count unchanged.
    """
    return {name: fn._cache_size() for name, fn in CONTROLLER_STEPS.items()}


class _ModelPool(threading.local):
    """Per-thread copies of the compiled template, reused across batches.

    Only the fields of ``batch_model.MODEL_FIELDS`` differ between episodes, and
    :func:`episode_models` writes all of them, so a reused copy is the same model
    as a fresh compile with its episode's fields. Per thread: two runs on two
    threads (a threaded Dask worker) never share a model.
    """

    def __init__(self):
        self.models: list[mujoco.MjModel] = []


_POOL = _ModelPool()


def episode_models(fields: dict, B: int) -> list:
    """One ``MjModel`` per episode: the template with its episode's fields.

    Args:
        fields: ``batch_model.episode_fields`` of the batch (numpy, leading batch axis).
        B: Episodes.

    Returns:
        ``B`` models, owned by this thread until its next call (the models of
        earlier calls are overwritten).
    """
    pool = _POOL.models
    while len(pool) < B:
        pool.append(bm._template().__copy__())
    models = pool[:B]
    for k in bm.MODEL_FIELDS:
        values = np.asarray(fields[k])
        for i, m in enumerate(models):
            getattr(m, k)[:] = values[i]
    return models


def _initial_state(models: list, fields: dict) -> np.ndarray:
    """Full-physics states (B, nstate) at the spring rest positions, at rest."""
    m = models[0]
    state = np.zeros((len(models), mujoco.mj_stateSize(m, _FULL)))
    state[:, _STATE_QPOS:_STATE_QPOS + m.nq] = np.asarray(fields["qpos0"])
    return state


def _report(models: list, data: mujoco.MjData, state: np.ndarray, idx: np.ndarray, obs: dict) -> None:
    """Write the kinematics of ``state[j]`` for each episode ``idx[j]`` into ``obs`` (in place).

    ``mj_step`` leaves the kinematics of the state it stepped from in ``MjData``
    (the reference loop reads those), so the report is that of the last substep's
    input state.
    """
    for j, i in enumerate(idx):
        m = models[i]
        mujoco.mj_setState(m, data, state[j], _FULL)
        mujoco.mj_kinematics(m, data)
        obs["xmat_ee"][i] = data.xmat[2].reshape(3, 3)
        obs["site_xpos"][i] = data.site_xpos
        obs["xmat_rec"][i] = data.xmat[3:5].reshape(2, 3, 3)


class _Stepper:
    """Steps the episodes of a batch through robot moves in the C engine, on threads.

    Holds each episode's full-physics state between moves and slots (the role of
    one ``MjData`` per episode in the reference loop). A move splits the episodes
    into chunks that worker threads take in turn; each chunk runs its substeps as
    ``mujoco.rollout`` calls of one step on the worker's own thread, which MuJoCo
    runs with the GIL released, so the chunks step in parallel and meet only once
    per move (a rollout's own thread pool would meet after every substep, and a
    core taken by another process then stalls every substep).
    """

    def __init__(self, models: list, fields: dict, nthread: int):
        self.models = models
        self.state = _initial_state(models, fields)
        B = len(models)
        self.nthread = max(1, min(nthread, B))
        self.obs = {"xmat_ee": np.zeros((B, 3, 3)), "site_xpos": np.zeros((B, 5, 3)),
                    "xmat_rec": np.zeros((B, 2, 3, 3)), "sensordata": np.zeros((B, models[0].nsensordata))}
        self._local = threading.local()
        self.executor = ThreadPoolExecutor(self.nthread) if self.nthread > 1 else None
        _report(models, self._worker()[1], self.state, np.arange(B), self.obs)

    def close(self):
        if self.executor is not None:
            self.executor.shutdown()

    def _worker(self):
        """This thread's rollout (no pool of its own) and ``MjData``."""
        w = getattr(self._local, "w", None)
        if w is None:
            w = self._local.w = (rollout.Rollout(nthread=0), mujoco.MjData(self.models[0]))
        return w

    def _move_chunk(self, idx: np.ndarray, active: np.ndarray, ps: np.ndarray, qs: np.ndarray) -> None:
        """All substeps of one move for the episodes ``idx``; writes their state and report."""
        ro, data = self._worker()
        m0 = self.models[0]
        models = [self.models[i] for i in idx]
        n, nstate = len(idx), self.state.shape[1]
        # The capture equalities are each step's control: a rollout otherwise resets
        # eq_active to the model's default (off).
        eq = np.ascontiguousarray(active[idx].astype(float)[:, None, :])
        wrist_vel = slice(_STATE_QPOS + m0.nq, _STATE_QPOS + m0.nq + 6)
        # Two state buffers, each a substep's input and the next one's output in turn.
        cur, out = self.state[idx][:, None, :], np.empty((n, 1, nstate))
        sens = np.empty((n, 1, m0.nsensordata))
        acc = np.zeros((n, m0.nsensordata))
        wp, wq = ps[idx], qs[idx]
        for j in range(bm.SUBSTEPS):
            if j:
                cur, out = out, cur
            # The robot writes the wrist pose and holds it still, as the reference loop does.
            cur[:, 0, _WRIST_QPOS.start:_WRIST_QPOS.start + 3] = wp[:, j]
            cur[:, 0, _WRIST_QPOS.start + 3:_WRIST_QPOS.stop] = wq[:, j]
            cur[:, 0, wrist_vel] = 0.0
            ro.rollout(models, [data], cur[:, 0], eq, control_spec=mujoco.mjtState.mjSTATE_EQ_ACTIVE.value,
                       nstep=1, skip_checks=True, state=out, sensordata=sens)
            if j >= G.N_MOVE:
                acc += sens[:, 0]
        _report(self.models, data, cur[:, 0], idx, self.obs)
        self.state[idx] = out[:, 0]
        self.obs["sensordata"][idx] = acc / (bm.SUBSTEPS - G.N_MOVE)

    def move(self, active: np.ndarray, ps: np.ndarray, qs: np.ndarray, idx: np.ndarray) -> dict:
        """One robot move of the episodes ``idx``: ``SUBSTEPS`` physics steps each.

        Args:
            active: (B, 2) bool, the capture equalities switched on.
            ps, qs: (B, SUBSTEPS, 3) and (B, SUBSTEPS, 4) wrist pose of every substep.
            idx: Episodes to step (the others keep their state and report).

        Returns:
            The plant's report (batched over all episodes): end-effector and
            receptacle orientations, site positions, and the force-torque reading
            averaged over the settling substeps (``grasp.N_MOVE`` on).
        """
        chunks = [c for c in np.array_split(idx, ROLLOUT_CHUNKS_PER_THREAD * self.nthread) if len(c)]
        if self.executor is None:
            for c in chunks:
                self._move_chunk(c, active, ps, qs)
        else:
            for f in [self.executor.submit(self._move_chunk, c, active, ps, qs) for c in chunks]:
                f.result()
        return self.obs


def _one_device(*trees):
    """The controller's inputs on one device.

    Its per-slot programs are small: split across the host devices a batch comes
    on, they cost more to dispatch than to run (128 episodes: 48 ms of controller
    per batch on two devices, 21 ms on one), and the rollouts use the cores anyway.
    """
    return jax.device_put(trees, jax.local_devices()[0])


def _close(closes, rel_eff, geometry: CaptureGeometry, from_first_contact: bool, executor=None) -> np.ndarray:
    """Close every closing finger pair of the batch with the C engine's contact model.

    Args:
        closes: (B, 2) bool, the pairs that close now.
        rel_eff: (B, 2, 3) the offsets they close at, tool frame [m].
        geometry: Finger and receptacle geometry.
        from_first_contact: Start each contact rollout at its first possible contact.
        executor: Threads to run the contact rollouts on (with ``from_first_contact``).

    Returns:
        (B, 2) bool: seated (False where no pair closes).
    """
    closes = np.asarray(closes)
    seated = np.zeros(closes.shape, bool)
    if closes.any():
        offsets = np.asarray(rel_eff)[closes] / bm.C.INCH
        seated[closes] = close_fingers(offsets, geometry, "mujoco", from_first_contact=from_first_contact,
                                       executor=executor).captured
    return seated


def run_grasp_native(cfg, table, params, ap, fields, geometry: CaptureGeometry | None = None, trace=None,
                     nthread: int | None = None):
    """The grasp sequences in the MuJoCo C engine, every episode of the batch at once.

    The controller and sensing functions are the same jitted JAX code as the MJX
    plant's, batched over episodes (one compile per batch shape); the physics
    substeps of the episodes that are not done run as ``mujoco.rollout`` calls on
    one worker thread per core, and every finger close is the contact model of
    :mod:`asal_batch.plants.capture` at the offset the pair closes at (the
    reference the MJX plant's table is measured with), started at its first
    possible contact. The same results as :func:`run_grasp_native_loop` on the
    same episodes.

    Args:
        cfg: Configuration knobs (traced).
        table: Install table (JAX arrays).
        params: Batched episode parameters.
        ap: Batched approach states.
        fields: Per-episode model fields (``batch_model.episode_fields``, numpy).
        geometry: The finger pair and receptacle (default: the paper's).
        trace: A list to append each slot's report and grasp state to (parity
            debugging); the report of a done episode is its last one.
        nthread: Stepping threads (default: the cores this process may use).

    Returns:
        Batched final :class:`~asal_batch.guidance.grasp.GraspState`.
    """
    geometry = geometry or CaptureGeometry()
    B = int(np.asarray(params.install).shape[0])
    cfg, table, params, ap = _one_device(cfg, table, params, ap)
    models = episode_models(fields, B)
    stepper = _Stepper(models, fields, host_device_count() if nthread is None else nthread)
    try:
        plan, gs, p_prev, r_prev = _native_start(cfg, table, params, ap)
        active = np.zeros((B, 2), bool)
        for k in range(P.GRASP_SLOTS):
            _, _, p_true, r_true = _native_command(cfg, table, params, plan, gs, k)
            ps, qs = (np.asarray(x) for x in _native_targets(p_prev, r_prev, p_true, r_true))
            idx = np.flatnonzero(~np.asarray(gs.done))
            # Copies: the stepper's arrays change with the next move, and a numpy array
            # handed to a jitted function may be aliased rather than copied.
            obs = {key: v.copy() for key, v in stepper.move(active, ps, qs, idx).items()}
            closes, rel_eff = _native_request(cfg, table, params, plan, gs, obs, p_true, r_true, p_prev, k)
            obs["seated"] = _close(closes, rel_eff, geometry, from_first_contact=True, executor=stepper.executor)
            gs, capture = _native_decide(cfg, table, params, plan, gs, obs, p_true, r_true, p_prev, k)
            if trace is not None:
                trace.append({"obs": obs,
                              "gs": jax.tree.map(np.asarray, gs), "p_true": np.asarray(p_true)})
            active = active | np.asarray(capture)
            p_prev, r_prev = p_true, r_true
    finally:
        stepper.close()
    return gs


# ---------------------------------------------------------------------------------
# The reference loop: the C-engine plant as it was before the rollouts (kept to check
# and to measure the plant above against; the controller steps are shared).


def _native_models(fields, B: int):
    """One compiled template ``MjModel`` with its episode's fields, and its ``MjData``
    at the spring rest positions, per episode."""

    models, datas = [], []
    for i in range(B):
        m = bm.compile_template()
        for k in bm.MODEL_FIELDS:
            getattr(m, k)[:] = np.asarray(fields[k][i])
        d = mujoco.MjData(m)
        d.qpos[:] = np.asarray(fields["qpos0"][i])
        mujoco.mj_forward(m, d)
        models.append(m)
        datas.append(d)
    return models, datas


def _native_move(models, datas, active, ps, qs) -> dict:
    """Step every episode's physics through one robot move in the C engine, one
    ``mj_step`` call per substep and episode (the reference loop).

    Returns:
        What the plant reports after the move, batched: the end-effector and
        receptacle orientations, the site positions and the force-torque reading
        averaged over the settling substeps.
    """

    B = len(models)
    obs = {"xmat_ee": np.zeros((B, 3, 3)), "site_xpos": np.zeros((B, 5, 3)),
           "xmat_rec": np.zeros((B, 2, 3, 3)), "sensordata": np.zeros((B, 6))}
    for i in range(B):
        m, d = models[i], datas[i]
        d.eq_active[:] = active[i]
        acc = np.zeros(m.nsensordata)
        for j in range(bm.SUBSTEPS):
            d.qpos[0:3] = ps[i, j]
            d.qpos[3:7] = qs[i, j]
            d.qvel[0:6] = 0.0
            mujoco.mj_step(m, d)
            if j >= G.N_MOVE:
                acc += d.sensordata
        obs["xmat_ee"][i] = d.xmat[2].reshape(3, 3)
        obs["site_xpos"][i] = d.site_xpos
        obs["xmat_rec"][i] = d.xmat[3:5].reshape(2, 3, 3)
        obs["sensordata"][i] = acc / (bm.SUBSTEPS - G.N_MOVE)
    return obs


def run_grasp_native_loop(cfg, table, params, ap, fields, geometry: CaptureGeometry | None = None, trace=None):
    """The reference loop: the C-engine plant before :func:`run_grasp_native`.

    One freshly compiled template ``MjModel`` and one ``MjData`` per episode, a
    Python loop calling ``mj_step`` for every substep of every episode (done
    episodes included), and every finger close rolled out from the start of its
    approach. The controller steps are the same jitted functions as
    :func:`run_grasp_native`'s, on one device as there, so the two differ only in
    how the physics is stepped (before, the controller ran split across the host
    devices: the same outcomes, float32 results that differ in their last bits, and
    27 ms more per 128 episodes). Slow; kept as the reference the plant is tested
    and measured against.

    Args:
        cfg, table, params, ap, fields, geometry, trace: As :func:`run_grasp_native`
            (the trace reports every episode's physics, done or not).

    Returns:
        Batched final :class:`~asal_batch.guidance.grasp.GraspState`.
    """
    geometry = geometry or CaptureGeometry()
    B = int(np.asarray(params.install).shape[0])
    cfg, table, params, ap = _one_device(cfg, table, params, ap)
    models, datas = _native_models(fields, B)
    plan, gs, p_prev, r_prev = _native_start(cfg, table, params, ap)
    active = np.zeros((B, 2), bool)
    for k in range(P.GRASP_SLOTS):
        _, _, p_true, r_true = _native_command(cfg, table, params, plan, gs, k)
        ps, qs = (np.asarray(x) for x in _native_targets(p_prev, r_prev, p_true, r_true))
        obs = _native_move(models, datas, active, ps, qs)
        closes, rel_eff = _native_request(cfg, table, params, plan, gs, obs, p_true, r_true, p_prev, k)
        obs["seated"] = _close(closes, rel_eff, geometry, from_first_contact=False)
        gs, capture = _native_decide(cfg, table, params, plan, gs, obs, p_true, r_true, p_prev, k)
        if trace is not None:
            trace.append({"obs": obs, "gs": jax.tree.map(np.asarray, gs), "p_true": np.asarray(p_true)})
        active = active | np.asarray(capture)
        p_prev, r_prev = p_true, r_true
    return gs
