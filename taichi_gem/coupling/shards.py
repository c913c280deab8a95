"""The cells of a run sharded over Ray actors, each a :class:`~taichi_gem.cell.batch.CellBatch`
of its own on its own Taichi backend (``taichi-gem run SCENE --workers N``; docs/distributed.md).

:class:`Workers` is the pool: ``Workers(n)`` starts a local Ray cluster of n CPUs,
``Workers(n, address)`` joins the cluster at ``address``; its n actors (:class:`CellShard`,
one process each, ``taichi_gem.init`` with the driver's arch and precision, one GPU each on
a GPU backend) start at the first batch and serve every batch of the pool after it.
``make_cells(..., workers=pool)`` (:func:`taichi_gem.coupling.fe2.make_cells`) then builds a
:class:`ShardedMaterial`: the coupling's :class:`~taichi_gem.coupling.fe2.CellMaterial`
(stresses, tangents, fallbacks, rescue, trial log: the same code) over a
:class:`ShardedBatch`, the batch seen whole. Worker k owns the contiguous block of Gauss
points ``blocks[k]``; a trial fans the step strain out and gathers the reports and
stresses in Gauss-point order, and the tangents in a second fan-out when the macro Newton
asks for them (after every shard has converged), ``commit`` / ``revert`` / the rescue's
settings fan out, and
``state_dict`` / ``load_state`` convert between the shards and the layout of one batch
(:func:`merged_states`, :func:`split_state`), so a checkpoint does not depend on the
number of workers.

A cell's arithmetic does not depend on the other cells of its batch, so on the CPU
backend the sharded run gives the bits of the single-process one, except where the cells'
solver couples its cells (docs/distributed.md, "What is the same"): a trial that fails
stops each shard at its own first failure (``give_up``,
:func:`taichi_gem.cell.solver.solve_step`), where one batch stops every cell at the
batch's first, so when cells of two shards were sub-stepping the cells that one batch
would have abandoned go on in their shard (counted: :attr:`ShardedBatch.stopped_apart`).

A worker that dies raises :class:`WorkerLost` (one line: the worker, its Gauss points, its
process) at the next fan-out; the pool replaces dead actors when it builds its next batch.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from dataclasses import dataclass, field

import numpy as np
import ray
from ray.exceptions import GetTimeoutError, RayActorError, RayTaskError

import taichi_gem
from taichi_gem.cell.batch import CellBatch
from taichi_gem.cell.params import ContactParams
from taichi_gem.cell.solver import RetryPolicy, StepReport, solve_step
from taichi_gem.cell.tangent import consistent_tangent
from taichi_gem.coupling.fe2 import CellMaterial
from taichi_gem.io.probes import cell_snapshot
from taichi_gem.runtime.backend import runtime_info

__all__ = ["Workers", "ShardedBatch", "ShardedMaterial", "CellShard", "WorkerLost", "Traffic",
           "blocks_of", "merged_states", "split_state"]

# the arrays of a batch's state_dict whose values are indices into the batch: partner disk
# of an entry, and mate entry q n + j (-1: none); renumbered between a shard and the whole
DISK_INDEX, ENTRY_INDEX = "e_j", "e_mate"
# per-disk and per-cell arrays a shard's state may lack (the predictor's sensitivity)
OPTIONAL = ("sens", "sens_ok")
# how long a worker may take to start (a process, Python, Taichi), s: past it the cluster
# is taken to lack what the worker asks for (a pending actor waits for ever otherwise)
START_TIMEOUT_S = 300.0
# how long a pool waits for the CPUs (GPUs) of actors that were just stopped, s (Ray gives
# them back asynchronously)
FREE_WAIT_S = 10.0


class WorkerLost(ConnectionError):
    """A worker of the pool died (its process was killed, its node lost): one line naming
    the worker, its Gauss points and its process. An ``OSError``, so ``taichi-gem`` prints
    it as one line; the run that met it keeps its last checkpoint."""


def blocks_of(n_gp: int, n_workers: int) -> list[tuple[int, int]]:
    """The contiguous Gauss-point ranges ``[start, stop)`` of ``n_workers`` workers, sizes
    differing by at most one (the first ones larger).

    >>> blocks_of(8, 3)
    [(0, 3), (3, 6), (6, 8)]
    """
    if not 1 <= n_workers <= n_gp:
        raise ValueError(f"{n_workers} workers for {n_gp} Gauss points: each worker needs at "
                         f"least one (at most {n_gp} workers)")
    size, extra = divmod(n_gp, n_workers)
    stops = np.cumsum([size + (k < extra) for k in range(n_workers)])
    return [(int(a), int(b)) for a, b in zip(np.concatenate([[0], stops[:-1]]), stops)]


# --------------------------------------------------------------------------- states
def merged_states(states, sizes) -> dict:
    """The ``CellBatch.state_dict`` of one batch from those of its shards, in order.

    Parameters
    ----------
    states : list of dict
        ``CellBatch.state_dict()`` of each shard (its ``n``, ``C``, ``M``: disks, cells,
        neighbour slots per disk).
    sizes : list of (C_k,) int arrays
        Disks per cell of each shard.

    Returns
    -------
    dict
        The state of the batch of all cells: per-disk and per-cell arrays concatenated;
        entry arrays (slot-major, ``e = q n + i``) widened to the largest M (empty slots 0,
        ``e_mate`` -1) and concatenated disk-wise, partner disks and mate entries renumbered;
        the crack log's cell column offset, its rows in the order of their load steps
        (stable); the predictor's sensitivity where some shard has one (zeros and
        ``sens_ok`` False for the others); ``step_index`` common; ``rebuilds`` (a count of
        neighbour-list builds, for reports) the largest. Slots past a disk's entry count
        hold no contact: their values pass unchanged.
    """
    n_s = [int(s["n"]) for s in states]
    C_s = [int(s["C"]) for s in states]
    M = max(int(s["M"]) for s in states)
    n, C = sum(n_s), sum(C_s)
    d0 = np.concatenate([[0], np.cumsum(n_s)[:-1]]).astype(np.int64)
    c0 = np.concatenate([[0], np.cumsum(C_s)[:-1]]).astype(np.int64)
    steps = {int(s["step_index"]) for s in states}
    if len(steps) != 1:
        raise RuntimeError(f"the shards are at different commits (step_index {sorted(steps)})")
    out = {"n": np.array(n), "C": np.array(C), "M": np.array(M),
           "step_index": np.array(steps.pop()),
           "rebuilds": np.array(max(int(s["rebuilds"]) for s in states))}
    cracks = [np.asarray(s["cracks"], dtype=np.float64).reshape(-1, 7).copy() for s in states]
    for rows, c in zip(cracks, c0):
        rows[:, 1] += c
    rows = np.concatenate(cracks)
    out["cracks"] = rows[np.argsort(rows[:, 0], kind="stable")]
    if any("sens" in s for s in states):
        out["sens"] = np.concatenate([np.asarray(s["sens"], dtype=np.float64) if "sens" in s
                                      else np.zeros((k, 3, 3)) for s, k in zip(states, n_s)])
        out["sens_ok"] = np.concatenate([np.asarray(s["sens_ok"], dtype=bool) if "sens" in s
                                         else np.zeros(k, dtype=bool)
                                         for s, k in zip(states, C_s)])
    done = set(out) | set(OPTIONAL)
    for key in states[0]:
        if key in done:
            continue
        parts = [np.asarray(s[key]) for s in states]
        if parts[0].ndim and len(parts[0]) == int(states[0]["n"]) * int(states[0]["M"]):
            out[key] = _merged_entries(key, parts, states, d0, n, M)
        else:  # per disk or per cell
            out[key] = np.concatenate(parts)
    return out


def _live(state) -> np.ndarray:
    """(M, n) bool: the slots of a state's entry arrays that hold a disk's entries."""
    M = int(state["M"])
    return np.arange(M)[:, None] < np.asarray(state["e_cnt"])[None, :]


def _merged_entries(key, parts, states, d0, n, M) -> np.ndarray:
    """An entry array of the whole batch (M n, ...) from the shards' (M_k n_k, ...)."""
    fill = -1 if key == ENTRY_INDEX else 0
    cols = []
    for a, s, d in zip(parts, states, d0):
        n_k, M_k = int(s["n"]), int(s["M"])
        a = a.reshape((M_k, n_k) + a.shape[1:])
        if key == DISK_INDEX:
            a = np.where(_live(s), a + d, a).astype(a.dtype)
        elif key == ENTRY_INDEX:
            q, j = np.divmod(np.maximum(a, 0), n_k)
            a = np.where(_live(s) & (a >= 0), q * n + d + j, a).astype(a.dtype)
        wide = np.full((M, n_k) + a.shape[2:], fill, dtype=a.dtype)
        wide[:M_k] = a
        cols.append(wide)
    whole = np.concatenate(cols, axis=1)
    return whole.reshape((M * n,) + whole.shape[2:])


def split_state(state: dict, cell_ranges, sizes) -> list[dict]:
    """The shards' ``CellBatch.state_dict`` from that of one batch (:func:`merged_states`
    inverted): shard k gets the cells ``cell_ranges[k]`` = (start, stop) with the batch's
    M neighbour slots, partner disks and mate entries renumbered, its crack rows and, where
    any of its cells has one, its sensitivity.

    Parameters
    ----------
    state : dict
        ``CellBatch.state_dict()`` of the whole batch (or a checkpoint's cells).
    cell_ranges : list of (int, int)
    sizes : (C,) int array
        Disks per cell of the whole batch.

    Raises
    ------
    ValueError
        If the state holds another number of cells or disks than ``sizes`` (one line).
    """
    sizes = np.asarray(sizes, dtype=np.int64)
    n, C, M = int(state["n"]), int(state["C"]), int(state["M"])
    if C != sizes.size or n != int(sizes.sum()):
        raise ValueError(f"checkpoint holds {C} cells / {n} disks, this batch {sizes.size} / "
                         f"{int(sizes.sum())}")
    d_of = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    cracks = np.asarray(state["cracks"], dtype=np.float64).reshape(-1, 7)
    shards = []
    for a, b in cell_ranges:
        d0, d1 = int(d_of[a]), int(d_of[b])
        n_k = d1 - d0
        part = {"n": np.array(n_k), "C": np.array(b - a), "M": np.array(M),
                "step_index": np.array(int(state["step_index"])),
                "rebuilds": np.array(int(state["rebuilds"]))}
        mine = (cracks[:, 1] >= a) & (cracks[:, 1] < b)
        rows = cracks[mine].copy()
        rows[:, 1] -= a
        part["cracks"] = rows
        if "sens" in state and np.asarray(state["sens_ok"])[a:b].any():
            part["sens"] = np.asarray(state["sens"])[d0:d1].copy()
            part["sens_ok"] = np.asarray(state["sens_ok"])[a:b].copy()
        for key, v in state.items():
            if key in part or key in OPTIONAL:
                continue
            v = np.asarray(v)
            if v.ndim and len(v) == n * M:
                part[key] = _split_entries(key, v, _live(state)[:, d0:d1], n, M, d0, d1)
            elif v.ndim and len(v) == n:
                part[key] = v[d0:d1].copy()
            elif v.ndim and len(v) == C:
                part[key] = v[a:b].copy()
            else:
                raise ValueError(f"cell state {key!r} of shape {v.shape} is neither per disk "
                                 f"({n}), per cell ({C}) nor per entry ({n * M})")
        shards.append(part)
    return shards


def _split_entries(key, v, live, n, M, d0, d1) -> np.ndarray:
    """The entries (M n_k, ...) of disks d0:d1 from an entry array (M n, ...) of the batch
    (``live``: (M, n_k) bool, the slots that hold entries)."""
    n_k = d1 - d0
    a = v.reshape((M, n) + v.shape[1:])[:, d0:d1]
    if key == DISK_INDEX:
        a = np.where(live, a - d0, a).astype(v.dtype)
    elif key == ENTRY_INDEX:
        q, j = np.divmod(np.maximum(a, 0), n)
        a = np.where(live & (a >= 0), q * n_k + j - d0, a).astype(v.dtype)
    return np.ascontiguousarray(a).reshape((M * n_k,) + v.shape[1:])


# --------------------------------------------------------------------------- the actor
class CellShard:
    """One worker: the :class:`CellBatch` of a block of Gauss points, in its own process
    (a Ray actor, :data:`CellShardActor`), on the backend ``arch`` / ``precision``.

    Every method takes and returns plain numpy arrays, dataclasses and dicts of them.
    """

    def __init__(self, arch: str, precision: str):
        self.runtime = taichi_gem.init(arch=arch, precision=precision)
        self.batch: CellBatch | None = None

    def where(self) -> dict:
        """This process: pid, node address, the resolved Taichi arch."""
        return {"pid": os.getpid(), "node": ray.util.get_node_ip_address(),
                "arch": self.runtime.resolved_arch}

    def build(self, packings, params, settings, bonds: bool) -> None:
        self.batch = CellBatch(packings, params, settings, bonds=bonds)

    def slots(self) -> int:
        """Neighbour slots per disk M of the batch."""
        return int(self.batch.M)

    def bond(self, factors, zero_at_bonding: bool) -> None:
        self.batch.bond_initial_contacts(factors=factors, zero_at_bonding=zero_at_bonding)

    def solve(self, dE, give_up, retry=None):
        """:func:`~taichi_gem.cell.solver.solve_step` under ``dE`` (C_k, 2, 2) with the
        retries ``retry``: the report as a dict of its fields, the (C_k, 3) Voigt stress,
        and the seconds it took."""
        t0 = time.perf_counter()
        rep = solve_step(self.batch, dE, give_up=give_up, retry=retry)
        stress = self.batch.stress_voigt()
        return dataclasses.asdict(rep), stress, time.perf_counter() - t0

    def tangent(self):
        """The (C_k, 3, 3) consistent tangent, the error bits, which cells' tangents went
        to the direct solve, the relative residuals of their condensation solves, and the
        seconds it took."""
        t0 = time.perf_counter()
        C = consistent_tangent(self.batch)
        b = self.batch
        return (C, b.err_np.copy(), np.asarray(b.tangent_direct), np.asarray(b.tangent_relres),
                time.perf_counter() - t0)

    def stress_voigt(self):
        return self.batch.stress_voigt()

    def commit(self) -> None:
        self.batch.commit()

    def revert(self) -> None:
        self.batch.revert()

    def set_settings(self, settings) -> None:
        self.batch.settings = settings

    def state_dict(self) -> dict:
        return self.batch.state_dict()

    def load_state(self, state: dict) -> None:
        self.batch.load_state(state)

    def contact_counts(self):
        return self.batch.contact_counts()

    def snapshot(self, c: int) -> dict:
        """:func:`~taichi_gem.io.probes.cell_snapshot` of the shard's cell ``c``."""
        return cell_snapshot(self.batch, c)

    def ping(self) -> None:
        return None


CellShardActor = ray.remote(CellShard)


# --------------------------------------------------------------------------- the pool
@dataclass
class Traffic:
    """What the fan-outs of a batch cost, per method: calls, array bytes sent and received
    (numpy ``nbytes`` of the arguments and results, all workers), the wall time from
    sending to the last result (s), and of it the time the slowest worker spent computing
    (s; the solve and the tangent report theirs), so ``seconds - busy`` is the overhead."""

    calls: dict = field(default_factory=dict)
    sent: dict = field(default_factory=dict)
    received: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)
    busy: dict = field(default_factory=dict)

    def add(self, method: str, sent: int, received: int, seconds: float) -> None:
        for d, v in ((self.calls, 1), (self.sent, sent), (self.received, received),
                     (self.seconds, seconds)):
            d[method] = d.get(method, 0) + v

    def add_busy(self, method: str, seconds: float) -> None:
        self.busy[method] = self.busy.get(method, 0.0) + seconds


def _nbytes(obj) -> int:
    """Bytes of the numpy arrays in ``obj`` (nested dicts, lists, tuples, dataclasses)."""
    if isinstance(obj, np.ndarray):
        return int(obj.nbytes)
    if isinstance(obj, dict):
        return sum(_nbytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(_nbytes(v) for v in obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return sum(_nbytes(getattr(obj, f.name)) for f in dataclasses.fields(obj))
    return 0


class Workers:
    """A pool of ``n`` Ray actors for the cells of a run (see the module docstring).

    Parameters
    ----------
    n : int
        Workers (actors), at least 1 and at most the Gauss points of the batch.
    address : str, optional
        A running Ray cluster (``ray start --head`` prints it; ``"auto"``: the one on this
        node). None: a local cluster of ``n`` CPUs, shut down by :meth:`close` (unless
        this process had connected to Ray before).
    arch, precision : str, optional
        Backend of every worker; default the driver's (:func:`taichi_gem.runtime_info`).

    Nothing starts before the first :meth:`batch`; use the pool as a context manager or
    call :meth:`close`.
    """

    def __init__(self, n: int, address: str | None = None, *, arch: str | None = None,
                 precision: str | None = None):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"workers must be an integer >= 1, got {n!r}")
        self.n = int(n)
        self.address = address
        rt = runtime_info() if arch is None or precision is None else None
        self.arch = arch if arch is not None else rt.arch
        self.precision = precision if precision is not None else rt.precision
        self.actors: list = []
        self.places: list[dict] = []
        self.generation = 0  # the batch the actors hold (ShardedBatch.generation)
        self.last_batch: ShardedBatch | None = None
        self._owns_ray = False

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Connect to Ray and start the actors that are not running (no-op when all run)."""
        if not ray.is_initialized():
            quiet = dict(log_to_driver=False, logging_level=logging.WARNING)
            if self.address is None:
                # a new local cluster, even where another one runs (ray start) or
                # RAY_ADDRESS names one: --workers without --ray-address is this machine's
                ray.init(address="local", num_cpus=self.n, include_dashboard=False, **quiet)
            else:
                ray.init(address=self.address, **quiet)
            self._owns_ray = True
        new = [k for k in range(self.n) if k >= len(self.actors) or not self._alive(k)]
        gpus = 1 if self.arch != "cpu" and ray.cluster_resources().get("GPU", 0) >= 1 else 0
        self._check_resources(len(new), gpus)
        for k in new:
            actor = CellShardActor.options(num_cpus=1, num_gpus=gpus).remote(self.arch,
                                                                            self.precision)
            if k < len(self.actors):
                self.actors[k] = actor
            else:
                self.actors.append(actor)
        got = self.fan_out("where", {k: () for k in range(self.n)}, timeout=START_TIMEOUT_S)
        self.places = [got[k] for k in range(self.n)]
        self._check_arch()

    def _check_resources(self, n_new: int, gpus: int) -> None:
        """The cluster has a free CPU (and GPU) for each of ``n_new`` workers to start
        (waiting up to :data:`FREE_WAIT_S` for what actors just stopped give back)."""
        where = f" at {self.address}" if self.address else ""
        deadline = time.monotonic() + FREE_WAIT_S
        while True:
            free = ray.available_resources()
            short = [(kind, need) for kind, need in (("CPU", n_new), ("GPU", n_new * gpus))
                     if need and free.get(kind, 0) < need]
            if not short:
                return
            if time.monotonic() > deadline:
                kind, need = short[0]
                raise ValueError(f"the Ray cluster{where} has {free.get(kind, 0):g} free "
                                 f"{kind}s, fewer than the {need} workers to start (one each)")
            time.sleep(0.2)

    def _check_arch(self) -> None:
        """Every worker runs the backend the driver resolved ``arch`` to (where the driver
        runs that arch): a worker's Taichi must not fall back to another."""
        rt = runtime_info()
        if rt.arch != self.arch:
            return
        for k, p in enumerate(self.places):
            if p["arch"] != rt.resolved_arch:
                raise ValueError(f"{self.describe(k)} runs Taichi on {p['arch']}, the driver "
                                 f"on {rt.resolved_arch}: --arch {self.arch} is not available "
                                 "there")

    def _alive(self, k: int) -> bool:
        try:
            ray.get(self.actors[k].ping.remote())
            return True
        except RayActorError:
            return False

    def close(self) -> None:
        """Stop the actors (and the local cluster this pool started)."""
        if ray.is_initialized():
            for a in self.actors:
                ray.kill(a)
        self.actors, self.places = [], []
        if self._owns_ray and ray.is_initialized():
            ray.shutdown()
        self._owns_ray = False

    def __enter__(self) -> "Workers":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ batches
    def batch(self, packings, params, settings, bonds=None) -> "ShardedBatch":
        """A :class:`ShardedBatch` of the packings (the arguments of :class:`CellBatch`);
        the pool's previous batch is released (:attr:`last_batch`: this one)."""
        self.last_batch = ShardedBatch(self, packings, params, settings, bonds)
        return self.last_batch

    def material(self, batch: "ShardedBatch", **kw) -> "ShardedMaterial":
        """The :class:`ShardedMaterial` over ``batch`` (keywords of :class:`CellMaterial`)."""
        return ShardedMaterial(batch, **kw)

    def pids(self) -> list[int]:
        """The workers' process ids (``places``)."""
        return [int(p["pid"]) for p in self.places]

    def describe(self, k: int, block: tuple[int, int] | None = None) -> str:
        """``'worker 1 (Gauss points 4-7, pid 123 on 10.0.0.2)'``."""
        p = self.places[k] if k < len(self.places) else {}
        gp = f"Gauss points {block[0]}-{block[1] - 1}, " if block is not None else ""
        return f"worker {k} ({gp}pid {p.get('pid', '?')} on {p.get('node', '?')})"

    def fan_out(self, method: str, args: dict, blocks=None, traffic: Traffic | None = None,
                timeout: float | None = None):
        """Call ``method`` on the workers ``args`` names (worker -> argument tuple) at once
        and gather the results (worker -> result); ``timeout`` (s) for each result.

        Raises
        ------
        WorkerLost
            A worker's process is gone (the first such worker, one line).
        ValueError
            A worker did not answer within ``timeout`` (a worker that cannot start).
        """
        t0 = time.perf_counter()
        refs = {k: getattr(self.actors[k], method).remote(*a) for k, a in args.items()}
        out = {}
        for k, ref in refs.items():
            block = blocks[k] if blocks is not None else None
            try:
                out[k] = ray.get(ref, timeout=timeout)
            except GetTimeoutError:
                raise ValueError(f"worker {k} did not answer {method} within {timeout:g} s "
                                 "(does the Ray cluster have a free CPU, or GPU, for it?)") \
                    from None
            except RayActorError as exc:
                lines = str(exc).strip().splitlines() or ["no reason given"]
                if exc.actor_init_failed:  # its taichi_gem.init raised: the last line says why
                    raise ValueError(f"{self.describe(k, block)} did not start: {lines[-1]}") \
                        from None
                raise WorkerLost(f"{self.describe(k, block)} died in {method}: {lines[0]}") \
                    from None
            except RayTaskError as exc:
                raise _reraised(exc.cause, self.describe(k, block)) from None
        if traffic is not None:
            traffic.add(method, _nbytes(list(args.values())), _nbytes(list(out.values())),
                        time.perf_counter() - t0)
        return out


def _reraised(cause: BaseException, who: str) -> BaseException:
    """The exception a worker raised, its message prefixed with the worker (its cell
    numbers are those of the worker's block)."""
    try:
        return type(cause)(f"{who}, its cells numbered from 0: {cause}")
    except Exception:  # an exception type with another constructor
        return RuntimeError(f"{who}: {type(cause).__name__}: {cause}")


# --------------------------------------------------------------------------- the batch
class ShardedBatch:
    """The cells of a batch in the workers of a :class:`Workers` pool, seen as one batch:
    what :class:`~taichi_gem.coupling.fe2.CellMaterial` and the run use of a
    :class:`CellBatch` (``C``, ``n``, ``M``, ``npf``, ``kn_np``, ``settings``, ``commit``,
    ``revert``, ``stress_voigt``, ``err_np``, ``tangent_direct``, ``tangent_relres``,
    ``state_dict``, ``load_state``, ``contact_counts``, ``bond_initial_contacts``) plus
    :meth:`solve` and :meth:`tangent`, fanned out to the shards and gathered in
    Gauss-point (cell) order.

    Parameters
    ----------
    workers : Workers
    packings, params, settings, bonds
        As for :class:`CellBatch` (``bonds`` None: when any cell's params are cohesive).

    Attributes
    ----------
    blocks : list of (int, int)
        Cell range ``[start, stop)`` of each worker (:func:`blocks_of`).
    traffic : Traffic
        What the fan-outs cost so far.

    Raises
    ------
    ValueError
        More workers than cells; a worker's batch refused its packings (the message names
        the worker).
    """

    def __init__(self, workers: Workers, packings, params, settings, bonds=None):
        packings = list(packings)
        self.C = len(packings)
        self.blocks = blocks_of(self.C, workers.n)
        params = [params] * self.C if isinstance(params, ContactParams) else list(params)
        if len(params) != self.C:
            raise ValueError(f"{self.C} packings but {len(params)} parameter sets")
        if bonds is None:
            bonds = any(p.cohesive for p in params)
        self.workers = workers
        self.nd_np = np.array([p.n for p in packings], dtype=np.int64)
        self.n = int(self.nd_np.sum())
        self.kn_np = np.array([p.kn for p in params], dtype=np.float64)
        self.npf = np.float64 if workers.precision == "float64" else np.float32
        self._settings = settings
        self.traffic = Traffic()
        self.stopped_apart = 0  # failed trials the workers may have stopped apart (_stopped_apart)
        self.err_np = np.zeros(self.C, dtype=np.int64)
        self.tangent_direct = np.zeros(self.C, dtype=bool)
        self.tangent_relres = np.zeros(self.C)
        self._stress: np.ndarray | None = None  # the trial stress of the last solve
        workers.start()
        workers.generation += 1
        self.generation = workers.generation
        self._fan("build", [(packings[a:b], params[a:b], settings, bool(bonds))
                            for a, b in self.blocks])

    # ------------------------------------------------------------------ plumbing
    def _fan(self, method: str, args=None) -> list:
        """``method`` on every worker (``args``: one tuple per worker, default none);
        results in worker order."""
        if self.generation != self.workers.generation:
            raise RuntimeError("this batch's workers hold another batch now (Workers.batch "
                               "was called again)")
        per = {k: (args[k] if args is not None else ()) for k in range(len(self.blocks))}
        out = self.workers.fan_out(method, per, self.blocks, self.traffic)
        return [out[k] for k in range(len(self.blocks))]

    def _split(self, a) -> list:
        """Rows of a per-cell array, one block per worker."""
        return [a[lo:hi] for lo, hi in self.blocks]

    # ------------------------------------------------------------------ protocol
    @property
    def settings(self):
        """The solver settings in force (setting them sets every worker's)."""
        return self._settings

    @settings.setter
    def settings(self, value) -> None:
        self._fan("set_settings", [(value,)] * len(self.blocks))
        self._settings = value

    @property
    def M(self) -> int:
        """Neighbour slots per disk of the batch seen whole: the largest of the workers'
        (one batch grows its slots by the same rule, to what its neediest cell needs)."""
        return max(self._fan("slots"))

    def solve(self, dE, give_up=None, retry=None) -> StepReport:
        """Equilibrium of every cell under the step strain ``dE`` ((2, 2) or (C, 2, 2)
        tensor) with ``give_up`` per worker (see the module docstring) and the retries
        ``retry`` (:class:`~taichi_gem.cell.solver.RetryPolicy`; default the settings');
        the report of the whole batch, in cell order."""
        dE = np.broadcast_to(np.asarray(dE, dtype=np.float64), (self.C, 2, 2))
        retry = RetryPolicy.of(self._settings) if retry is None else retry
        parts = self._fan("solve", [(np.ascontiguousarray(d), give_up, retry)
                                    for d in self._split(dE)])
        self.traffic.add_busy("solve", max(p[2] for p in parts))
        self._stress = np.concatenate([p[1] for p in parts])
        reports = [p[0] for p in parts]
        rep = _merged_report(reports)
        self.err_np = rep.error.copy()
        if give_up is not None and not rep.all_converged and _stopped_apart(reports, retry):
            self.stopped_apart += 1
        return rep

    def tangent(self) -> np.ndarray:
        """(C, 3, 3) consistent tangent of the converged trial (sets ``err_np``,
        ``tangent_direct``, ``tangent_relres`` as one batch's tangent does)."""
        parts = self._fan("tangent")
        self.traffic.add_busy("tangent", max(p[4] for p in parts))
        self.err_np = np.concatenate([p[1] for p in parts])
        self.tangent_direct = np.concatenate([p[2] for p in parts])
        self.tangent_relres = np.concatenate([p[3] for p in parts])
        return np.concatenate([p[0] for p in parts])

    def stress_voigt(self) -> np.ndarray:
        """(C, 3) Voigt stress of the trial state, MPa (of the last solve, or gathered)."""
        if self._stress is None:
            self._stress = np.concatenate(self._fan("stress_voigt"))
        return self._stress.copy()

    def commit(self) -> None:
        self._fan("commit")
        self._stress = None

    def revert(self) -> None:
        self._fan("revert")
        self._stress = None

    def state_dict(self) -> dict:
        """The ``CellBatch.state_dict`` of the batch seen whole (:func:`merged_states`)."""
        return merged_states(self._fan("state_dict"), self._split(self.nd_np))

    def load_state(self, state: dict) -> None:
        """Restore a ``CellBatch.state_dict`` of a batch of the same packings, written by
        one batch or by any number of workers (:func:`split_state`)."""
        parts = split_state(state, self.blocks, self.nd_np)
        self._fan("load_state", [(p,) for p in parts])
        self._stress = None

    def contact_counts(self) -> np.ndarray:
        """(C, 3) int: active contacts, sliding contacts, broken bonds."""
        return np.concatenate(self._fan("contact_counts"))

    def bond_initial_contacts(self, factors=None, zero_at_bonding=False) -> None:
        """``CellBatch.bond_initial_contacts`` of every cell; ``factors`` (n M,) the
        strength factors of the batch seen whole (slot-major, M = :attr:`M`)."""
        if factors is None:
            args = [(None, zero_at_bonding)] * len(self.blocks)
        else:
            slots = self._fan("slots")
            M = max(slots)
            f = np.asarray(factors, dtype=np.float64).reshape(M, self.n)
            d = np.concatenate([[0], np.cumsum(self.nd_np)])
            args = [(np.ascontiguousarray(f[:m, d[a]:d[b]]).reshape(-1), zero_at_bonding)
                    for (a, b), m in zip(self.blocks, slots)]
        self._fan("bond", args)
        self._stress = None

    def snapshot(self, c: int) -> dict:
        """:func:`~taichi_gem.io.probes.cell_snapshot` of cell ``c`` (from its worker)."""
        k = next(i for i, (a, b) in enumerate(self.blocks) if a <= c < b)
        out = self.workers.fan_out("snapshot", {k: (c - self.blocks[k][0],)}, self.blocks,
                                   self.traffic)
        return out[k]


def _stopped_apart(reports: list[dict], retry) -> bool:
    """Whether a failed trial may have left the bits of one batch: with the cells'
    sub-steps on, cells of two or more workers sub-stepped or failed, so a worker may have
    gone on past the round at which one batch stops them all (``give_up``; the module
    docstring). An over-estimate: True does not mean the bits differ."""
    if retry.max_substeps <= 1:
        return False
    busy = [bool((r["substeps"] is not None and np.any(np.asarray(r["substeps"]) > 1))
                 or not np.all(r["converged"])) for r in reports]
    return sum(busy) >= 2


def _merged_report(parts: list[dict]) -> StepReport:
    """One :class:`StepReport` from the workers' (dicts of its fields), in cell order:
    arrays concatenated, counts summed."""
    merged = {}
    for f in dataclasses.fields(StepReport):
        vals = [p[f.name] for p in parts]
        if any(v is None for v in vals):
            merged[f.name] = None
        elif isinstance(vals[0], np.ndarray):
            merged[f.name] = np.concatenate(vals)
        else:
            merged[f.name] = sum(vals)
    return StepReport(**merged)


# --------------------------------------------------------------------------- the material
class ShardedMaterial(CellMaterial):
    """:class:`~taichi_gem.coupling.fe2.CellMaterial` over a :class:`ShardedBatch`: the
    same trial, commit, revert, rescue, statistics and checkpoints, with the cells' solve
    and tangent fanned out (:meth:`ShardedBatch.solve`, :meth:`ShardedBatch.tangent`)."""

    def solve_cells(self, dE, give_up=None) -> StepReport:
        return self.batch.solve(dE, give_up=give_up, retry=self.retry_policy)

    def cells_tangent(self) -> np.ndarray:
        return self.batch.tangent()

    def cell_snapshot(self, gp: int) -> dict:
        return self.batch.snapshot(gp)
