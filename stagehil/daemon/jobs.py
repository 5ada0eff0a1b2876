"""The identification job, as the service sees it: the excitation goes to the loop through
shared memory, the fit runs in a worker process, the new model goes back to the loop.

    collecting (the loop plays the excitation, open loop, and records the response)
      -> fitting (a worker process fits, validates and writes the model)
      -> done | failed | aborted

The fit takes seconds of CPU. It runs in its own process, under ``SCHED_BATCH`` at nice 10
and kept off the loop's CPU, so the service process goes on answering requests and draining
telemetry (``status`` does not wait for the fit or the loop), and the loop is never
disturbed by it. The worker dies with the service (``PR_SET_PDEATHSIG``).

Every path frees what the job made: :meth:`IdentifyJob.close` ends the worker and unlinks
the shared memory, and it is called whatever the job's end (done, failed, aborted, refused
by the loop, daemon shutdown).
"""

from __future__ import annotations

import os
import signal
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np

from stagehil.config import Config
from stagehil.daemon.startup import die_with_parent, keep_off_cpus

FIT_NICE = 10


class IdentifyJob:
    """One identification job: its shared buffer, its worker, and ``result`` (``status.job_result``).

    Parameters
    ----------
    cfg : Config
        The daemon's configuration (``[identify]`` and the loop rate make the excitation).
    signal_ : stagehil.workflows.identify.IdentificationSignal
        The piezo voltages to play.
    method : str or None
        ``nnls`` or ``lms`` (None: ``[identify] method``).
    path : Path
        Where the model is written.
    """

    def __init__(self, cfg: Config, signal_, method: str | None, path: Path):
        self.cfg = cfg
        self.signal = signal_
        self.method = method
        self.path = Path(path)
        n = signal_.u_v.size
        self.n = n
        self.shm: shared_memory.SharedMemory | None = shared_memory.SharedMemory(create=True, size=16 * n)
        buf = np.ndarray((2, n), dtype=np.float64, buffer=self.shm.buf)
        buf[0] = signal_.u_v
        buf[1] = np.nan
        del buf  # no view of the block outlives close()
        self.state = "collecting"
        self.collected = False  # the loop said the excitation is over
        self.aborted = False
        self.worker = None
        self._conn = None
        self.result: dict = {"state": "collecting", "samples": n, "duration_s": n * cfg.period_s,
                             "model_path": str(self.path)}

    @property
    def shm_name(self) -> str:
        return self.shm.name

    def begin_fit(self) -> None:
        """Start the worker that fits the recorded response (the loop has let go of the buffer)."""
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe(duplex=False)
        s = self.signal
        self.worker = ctx.Process(
            target=fit_main, name="stagehil-identify-fit", daemon=True,
            args=(self.cfg, self.shm.name, self.n, s.n_train, s.precondition, self.method, str(self.path), child, os.getpid()),
        )
        self.worker.start()
        child.close()
        self._conn = parent
        self.state = "fitting"
        self.result = {**self.result, "state": "fitting"}

    def poll_fit(self) -> bool:
        """True once the fit has ended (``state`` is then ``done`` or ``failed``)."""
        if self.worker is None:
            return False
        if self._conn.poll(0):
            try:
                out = self._conn.recv()
            except EOFError:
                out = {"ok": False, "error": f"the fit worker ended without a result (exit code {self.worker.exitcode})"}
        elif not self.worker.is_alive():
            out = {"ok": False, "error": f"the fit worker ended without a result (exit code {self.worker.exitcode})"}
        else:
            return False
        if out["ok"]:
            self.state, self.result = "done", {"state": "done", **out["result"]}
        else:
            self.state, self.result = "failed", {"state": "failed", "error": out["error"], "model_path": str(self.path)}
        return True

    def abort(self) -> None:
        self.state, self.result = "aborted", {"state": "aborted", "model_path": str(self.path)}

    def close(self) -> None:
        """End the worker if it still runs, unlink the shared memory. Idempotent."""
        if self.worker is not None:
            if self.worker.is_alive():
                self.worker.kill()
            self.worker.join(timeout=2.0)
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self.shm is not None:
            shm, self.shm = self.shm, None
            shm.close()
            try:
                shm.unlink()
            except FileNotFoundError:
                pass


def fit_main(cfg: Config, shm_name: str, n: int, n_train: int, precondition: int, method, out_path: str, conn,
             parent_pid: int) -> None:
    """Entry point of the fit worker process: read the excitation and the response from the
    job's shared memory, fit, validate and write the model, send ``{"ok", "result" | "error"}``."""
    if not die_with_parent(parent_pid, signal.SIGKILL):
        return
    # Yield to the service, but keep making progress on a busy machine: SCHED_BATCH (no
    # wake-up preemption of others) at nice 10 (a tenth of a normal process's share when they
    # compete; SCHED_IDLE would starve the fit whenever anything else runs), on every thread
    # (BLAS starts its own), all of them off the loop's CPU.
    for tid in (int(t) for t in os.listdir("/proc/self/task")):
        try:
            os.sched_setscheduler(tid, os.SCHED_BATCH, os.sched_param(0))
        except (AttributeError, OSError):
            pass
        try:
            os.setpriority(os.PRIO_PROCESS, tid, FIT_NICE)  # per thread on Linux
        except OSError:
            pass
    if cfg.loop.cpu is not None:
        keep_off_cpus({cfg.loop.cpu})
    try:
        from dataclasses import replace

        from stagehil.workflows.identify import fit_identification, identification_signal

        shm = shared_memory.SharedMemory(name=shm_name)
        try:
            buf = np.ndarray((2, n), dtype=np.float64, buffer=shm.buf)
            u, y = buf[0].copy(), buf[1].copy()
            del buf
        finally:
            shm.close()
        # the signal's layout (where the KP part ends, the dynamics test's plan) is a function
        # of the config alone; the samples played are the ones shared
        signal_ = replace(identification_signal(cfg), u_v=u)
        if (signal_.n_train, signal_.precondition) != (n_train, precondition):
            raise RuntimeError("the identification signal of this config differs from the one played")
        result = fit_identification(cfg, signal_, y, method=method, out_path=Path(out_path))
        conn.send({"ok": True, "result": result})
    except Exception as exc:  # reported in status.job_result
        conn.send({"ok": False, "error": f"{type(exc).__name__}: {exc}"})
    finally:
        conn.close()
