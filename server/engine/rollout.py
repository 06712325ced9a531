"""Batched rollouts in MuJoCo's C code, with the residual-ready time alignment.

``mujoco.rollout`` records ``state[:, k] = x_{k+1}`` (after step ``k``) and
``sensordata[:, k]`` at ``(x_k, u_k)`` (inside step ``k``'s forward pass). To give a residual
``T`` knots whose state, action and sensors line up, an engine call runs ``T`` physics steps with
actions ``u_0 .. u_{T-1}`` and returns knots ``x_0 .. x_{T-1}``: the start state followed by
``state[:, :-1]``. The last step only serves the terminal knot's sensors (its resulting state is
not used). Mocap poses and userdata enter every step through the control spec, because rollouts
otherwise start from the model's defaults.

A rollout that diverges is detected and reported in ``failed``, never raised: ``mujoco.rollout``
resets a diverged rollout and stops it, so its clock falls short; ``mujoco.batch`` (closed loop)
resets it and steps on, so there MuJoCo's own divergence warnings of each copy are counted.
"""

from __future__ import annotations

import os
import time as _time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import mujoco
import numpy as np
from mujoco import batch as mj_batch
from mujoco import rollout as mj_rollout

from recede.server.engine.state import FULLPHYSICS, State, state_offsets
from recede.server.engine.task import Rollout, sensor_slices

_S = mujoco.mjtState


# MuJoCo's warnings that mean a simulation went bad and was reset (mjtWarning).
_DIVERGENCE = [int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADCTRL)]


def _divergence_warnings(batch: mj_batch.Batch) -> np.ndarray:
    """``(nbatch,)`` how many divergence warnings each copy of a batch has raised so far."""
    return batch.warning[:, _DIVERGENCE, 1].sum(axis=1)


def available_cpus() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@dataclass(frozen=True)
class Execution:
    """How a batch is spread over threads.

    Attributes:
        strategy: ``"single"`` (the calling thread), ``"split"`` (the batch cut into contiguous
            chunks that the caller and sleeping worker threads take in turn, each with a
            single-threaded ``mujoco.rollout``) or ``"pool"`` (MuJoCo's own thread pool).
        threads: threads taking part.
    """

    strategy: str
    threads: int


# On a tie the split is preferred: its idle workers sleep instead of spinning, which leaves the
# cores to the planner's numpy work after the rollout. The pool must be this much faster to win.
_POOL_MARGIN = 0.9
# Timed runs of each candidate execution on the first batch of a shape (the minimum counts).
_CALIBRATION_REPEATS = 5
# Chunks per thread in a split: more balance uneven rollouts, each costs a few microseconds.
_CHUNKS_PER_THREAD = 4


class RolloutEngine:
    """Rolls out batches of action sequences from one start state.

    Buffers persist, so a call allocates nothing large. The first batch of each shape is timed
    under each candidate :class:`Execution` (one thread; a split over all CPUs; MuJoCo's pool over
    all CPUs) and the fastest is kept for that shape. Results are bit-identical whichever runs:
    each rollout is independent. On small batches one thread often wins, because a hand-off costs
    more than it saves.

    Not thread-safe: use one engine per planner.

    Args:
        model: the planning model.
        nthread: None to choose the thread count by timing; 0 or 1 for the calling thread only;
            N for N threads (split or pool, chosen by timing).
    """

    def __init__(self, model: mujoco.MjModel, nthread: int | None = None):
        self.model = model
        self._ncpu = available_cpus()
        self._fixed_threads = nthread
        self._executions: dict[tuple[int, int], Execution] = {}
        nmax = max(self._ncpu, nthread or 0, 1)
        self._rollouts = [mj_rollout.Rollout(nthread=0) for _ in range(nmax)]
        self._datas = [[mujoco.MjData(model)] for _ in range(nmax)]
        self._workers: ThreadPoolExecutor | None = None
        self._pools: dict[int, tuple[mj_rollout.Rollout, list[mujoco.MjData]]] = {}
        self._batches: dict[tuple[int], tuple[mj_batch.Batch, dict[str, np.ndarray]]] = {}
        # The start vector: a reset MjData's full-physics state (plugin and history defaults),
        # with time, qpos, qvel and act overwritten from each start state.
        self._x0_template = np.empty(mujoco.mj_stateSize(model, FULLPHYSICS))
        mujoco.mj_getState(model, mujoco.MjData(model), self._x0_template, FULLPHYSICS)
        self._buffers: dict[tuple[int, int], tuple[np.ndarray, ...]] = {}
        self._sensor_slices = sensor_slices(model)

        spec = int(_S.mjSTATE_CTRL)
        if model.nmocap:
            spec |= int(_S.mjSTATE_MOCAP_POS | _S.mjSTATE_MOCAP_QUAT)
        if model.nuserdata:
            spec |= int(_S.mjSTATE_USERDATA)
        self._control_spec = spec
        self._control_offsets = state_offsets(model, spec)
        self._ncontrol = mujoco.mj_stateSize(model, spec)
        # With applied wrenches (robust planning's pushes) the control also carries xfrc_applied.
        push = spec | int(_S.mjSTATE_XFRC_APPLIED)
        self._push_spec = (push, state_offsets(model, push), mujoco.mj_stateSize(model, push))
        offsets = state_offsets(model, int(FULLPHYSICS))
        self._time = offsets[int(_S.mjSTATE_TIME)].start
        self._qpos = offsets[int(_S.mjSTATE_QPOS)]
        self._qvel = offsets[int(_S.mjSTATE_QVEL)]
        self._act = offsets[int(_S.mjSTATE_ACT)]
        self.nstate = mujoco.mj_stateSize(model, FULLPHYSICS)

    def reserve_cpus(self, count: int) -> None:
        """Leaves ``count`` CPUs to other work: rollouts use at most ``ncpu - count`` threads.

        Execution choices are redone at the next batch of each shape. ``0`` lifts the reserve.
        """
        # Never more threads than the rollout objects built for this engine (the machine's CPUs
        # then): the affinity may have widened since.
        limit = min(max(1, available_cpus() - max(count, 0)), len(self._rollouts))
        if limit != self._ncpu:
            self._ncpu = limit
            self._executions.clear()

    @property
    def executions(self) -> dict[tuple[int, int], Execution]:
        """The execution chosen for each ``(B, T)`` seen so far."""
        return dict(self._executions)

    def close(self) -> None:
        """Stops the worker threads and pools."""
        if self._workers is not None:
            self._workers.shutdown()
            self._workers = None
        for pool, _ in self._pools.values():
            pool.close()
        self._pools.clear()

    def _buffers_for(self, B: int, T: int, push: bool = False) -> tuple[np.ndarray, ...]:
        key = (B, T, push) if push else (B, T)
        if key not in self._buffers:
            m = self.model
            self._buffers[key] = (
                np.zeros((B, T, self._push_spec[2] if push else self._ncontrol)),  # control input
                np.zeros((B, T, self.nstate)),  # rollout state output
                np.zeros((B, T, m.nsensordata)),  # rollout sensordata output
                np.zeros((B, T, self.nstate)),  # knot states
                np.zeros((B, self.nstate)),  # start states (the fast path does not broadcast)
                [m] * B,  # one model per rollout, as the fast path expects
            )
        return self._buffers[key]

    def _spec_of(self, control: np.ndarray) -> int:
        return self._control_spec if control.shape[2] == self._ncontrol else self._push_spec[0]

    def _run_part(self, k: int, part: slice, x0, control, out) -> None:
        state, sensordata, models = out
        self._rollouts[k].rollout(
            models[part],
            self._datas[k],
            x0[part],
            control[part],
            control_spec=self._spec_of(control),
            skip_checks=True,
            nstep=control.shape[1],
            state=state[part],
            sensordata=sensordata[part],
        )

    def run(self, execution: Execution, x0: np.ndarray, control: np.ndarray, out: tuple) -> None:
        """Runs ``mujoco.rollout`` on raw arrays (no knots, no failure checks).

        Args:
            execution: how to spread the batch.
            x0: ``(B, nstate)`` start states.
            control: ``(B, nstep, ncontrol)`` controls in this engine's control spec (with
                ``xfrc_applied`` appended where the last axis is that spec's size).
            out: ``(state, sensordata, models)``: output arrays and ``B`` models.
        """
        B = x0.shape[0]
        n = min(execution.threads, B)
        if execution.strategy == "single" or n <= 1:
            self._run_part(0, slice(0, B), x0, control, out)
        elif execution.strategy == "pool":
            if n not in self._pools:
                self._pools[n] = (mj_rollout.Rollout(nthread=n),
                                  [mujoco.MjData(self.model) for _ in range(n)])
            pool, datas = self._pools[n]
            state, sensordata, models = out
            pool.rollout(models, datas, x0, control, control_spec=self._spec_of(control),
                         skip_checks=True, nstep=control.shape[1], state=state,
                         sensordata=sensordata)
        else:
            # Work sharing: the batch is cut into chunks that the caller and the workers take in
            # turn, so the caller starts at once and nobody waits long for a late worker.
            if self._workers is None:
                self._workers = ThreadPoolExecutor(
                    max_workers=len(self._rollouts) - 1, thread_name_prefix="recede-rollout")
            nchunks = min(B, _CHUNKS_PER_THREAD * n)
            bounds = [B * k // nchunks for k in range(nchunks + 1)]
            chunks = iter(range(nchunks))

            def take(k: int) -> None:
                for c in chunks:  # next() on a shared iterator is atomic under the GIL
                    self._run_part(k, slice(bounds[c], bounds[c + 1]), x0, control, out)

            futures = [self._workers.submit(take, k) for k in range(1, n)]
            take(0)
            for f in futures:
                f.result()

    def _choose(self, B: int, T: int, x0: np.ndarray, control: np.ndarray, out) -> Execution:
        if (B, T) in self._executions:
            return self._executions[(B, T)]
        n = self._ncpu if self._fixed_threads is None else max(self._fixed_threads, 1)
        candidates = [Execution("single", 1)]
        if n > 1 and B > 1:
            if self._fixed_threads is not None:
                candidates = []
            candidates += [Execution("split", n), Execution("pool", n)]
        best: dict[Execution, float] = {}
        if len(candidates) > 1:
            for _ in range(_CALIBRATION_REPEATS):
                for c in candidates:
                    t0 = _time.perf_counter()
                    self.run(c, x0, control, out)
                    best[c] = min(best.get(c, np.inf), _time.perf_counter() - t0)
            for c in candidates:
                if c.strategy == "pool":
                    best[c] /= _POOL_MARGIN
        choice = min(best, key=best.get) if best else candidates[0]
        self._executions[(B, T)] = choice
        return choice

    def rollout(
        self,
        start: State,
        actions: np.ndarray,
        models: list[mujoco.MjModel] | None = None,
        xfrc_applied: np.ndarray | None = None,
    ) -> tuple[Rollout, np.ndarray]:
        """Rolls out ``B`` action sequences of ``T`` knots from ``start``.

        Args:
            start: the start state (time, qpos, qvel, act, mocap, userdata).
            actions: ``(B, T, nu)`` the action at each knot.
            models: ``B`` models, one per rollout (copies of this engine's model with other
                parameters: robust planning's randomised copies); None for the model itself.
            xfrc_applied: ``(B, T, nbody, 6)`` wrenches applied at each knot's step (N, N m);
                None for none.

        Returns:
            ``(rollout, failed)``: the knots as a :class:`Rollout` whose arrays are views into
            buffers reused by the next call, and ``(B,)`` booleans marking diverged rollouts.
        """
        m = self.model
        B, T, _ = actions.shape
        push = xfrc_applied is not None
        control, state_out, sensor_out, knots, x0, own_models = self._buffers_for(B, T, push)
        offs = self._push_spec[1] if push else self._control_offsets
        control[..., offs[int(_S.mjSTATE_CTRL)]] = actions
        if push:
            control[..., offs[int(_S.mjSTATE_XFRC_APPLIED)]] = xfrc_applied.reshape(B, T, -1)
        if models is None:
            models = own_models
        elif len(models) != B:
            raise ValueError(f"rollout: {len(models)} models for {B} rollouts")
        if m.nmocap:
            control[..., offs[int(_S.mjSTATE_MOCAP_POS)]] = start.mocap_pos.ravel()
            control[..., offs[int(_S.mjSTATE_MOCAP_QUAT)]] = start.mocap_quat.ravel()
        if m.nuserdata:
            control[..., offs[int(_S.mjSTATE_USERDATA)]] = start.userdata
        x0[:] = self._x0_template
        x0[:, self._time] = start.time
        x0[:, self._qpos] = start.qpos
        x0[:, self._qvel] = start.qvel
        x0[:, self._act] = start.act
        out = (state_out, sensor_out, models)
        self.run(self._choose(B, T, x0, control, out), x0, control, out)

        knots[:, 0] = x0[0]
        knots[:, 1:] = state_out[:, :-1]
        # MuJoCo's own checks stop a rollout whose state goes bad (non-finite or huge qpos, qvel
        # or qacc); its clock then stops, so the final time falls short of T steps. Non-finite
        # sensor values surface as non-finite costs, which the evaluation marks failed.
        expected_end = start.time + T * m.opt.timestep
        failed = ~(np.abs(state_out[:, -1, self._time] - expected_end) <= 0.5 * m.opt.timestep)

        rollout = Rollout(
            time=knots[..., self._time],
            qpos=knots[..., self._qpos],
            qvel=knots[..., self._qvel],
            act=knots[..., self._act],
            ctrl=control[..., offs[int(_S.mjSTATE_CTRL)]],
            sensordata=sensor_out,
            mocap_pos=start.mocap_pos,
            mocap_quat=start.mocap_quat,
            userdata=start.userdata,
            sensor_slices=self._sensor_slices,
        )
        return rollout, failed

    def closed_loop(
        self,
        start: State,
        nbatch: int,
        T: int,
        controller: Callable[[int, np.ndarray, np.ndarray, np.ndarray], np.ndarray],
    ) -> tuple[Rollout, np.ndarray]:
        """Rolls out ``nbatch`` copies of a feedback controller from ``start``, ``T`` knots.

        A feedback policy needs each action from the state it produced, so this steps all copies
        together with ``mujoco.batch`` (in C, the GIL released), calling ``controller`` once per
        step with the whole batch's state: the loop is over time, the work inside is vectorised
        over the batch. Alignment and failure detection are those of :meth:`rollout`.

        Args:
            start: the start state.
            nbatch: number of copies ``B``.
            T: knots per copy.
            controller: ``(knot, qpos (B, nq), qvel (B, nv), act (B, na)) -> ctrl (B, nu)``,
                called for knots ``0 .. T-2``; the terminal knot repeats the last action.

        Returns:
            ``(rollout, failed)`` as :meth:`rollout`; the arrays are fresh (not reused).
        """
        m = self.model
        key = (nbatch,)
        if key not in self._batches:
            b = mj_batch.Batch(m, nbatch, nthread=1)
            self._batches[key] = (b, {f: b.bind(f) for f in (
                "time", "qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "userdata",
                "sensordata")})
        batch, f = self._batches[key]
        # A fresh start for every copy (warning counters, warmstart, plugin and history state),
        # then the start state; the forward pass is left to the first step.
        batch.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)
        f["time"][:] = start.time
        f["qpos"][:] = start.qpos
        f["qvel"][:] = start.qvel
        f["act"][:] = start.act
        f["mocap_pos"][:] = start.mocap_pos
        f["mocap_quat"][:] = start.mocap_quat
        f["userdata"][:] = start.userdata
        B = nbatch
        time = np.empty((B, T))
        qpos, qvel, act = np.empty((B, T, m.nq)), np.empty((B, T, m.nv)), np.empty((B, T, m.na))
        ctrl, sensors = np.empty((B, T, m.nu)), np.empty((B, T, m.nsensordata))
        for k in range(T):
            time[:, k], qpos[:, k], qvel[:, k], act[:, k] = (
                f["time"], f["qpos"], f["qvel"], f["act"])
            ctrl[:, k] = controller(k, qpos[:, k], qvel[:, k], act[:, k]) if k < T - 1 else (
                ctrl[:, k - 1] if k else controller(0, qpos[:, 0], qvel[:, 0], act[:, 0]))
            f["ctrl"][:] = ctrl[:, k]
            batch.step()
            sensors[:, k] = f["sensordata"]  # computed at (x_k, u_k) inside this step
        # A copy that diverged was reset and stepped on, so its clock tells nothing (from a start
        # near 0 it even ends on time), but MuJoCo counted a warning: the counters start at 0
        # (the batch was reset above) and count with autoreset off too.
        failed = (_divergence_warnings(batch) > 0) | ~np.isfinite(qpos).all(axis=(1, 2))
        rollout = Rollout(
            time=time, qpos=qpos, qvel=qvel, act=act, ctrl=ctrl, sensordata=sensors,
            mocap_pos=start.mocap_pos, mocap_quat=start.mocap_quat, userdata=start.userdata,
            sensor_slices=self._sensor_slices,
        )
        return rollout, failed
