"""A child process for the supervised step's Adam loop (`dgps.policy.packed_adam.packed_adam_loop`,
or `stacked_adam_loop` for a lockstep batch's networks).

With `pipeline=true` a thread samples and fits the next iteration while the main thread runs the
supervised step. Both issue thousands of small torch ops, each of which takes the GIL to parse
its arguments, so in one process they slow each other down (docs/performance.md, change 14). In a
child process the loop has its own interpreter: the main thread only waits on a pipe.

The child runs the same ops on the same inputs with the same number of torch threads, compiled
by TorchScript (it holds the GIL throughout, which here is the child's alone), so its results are
bitwise those of the in-process eager loop (tests/test_supervised_worker.py). It is a
plain `python -m dgps.policy.worker` subprocess, not multiprocessing's spawn, which would
re-import the parent's main module (hydra, warp) in the child. Messages are pickled tuples over
two pipes; a child that died is restarted once per call, and an error in it is raised here.

Ctrl-C is the parent's to handle: the child runs in a process group of its own and ignores
SIGINT, so a terminal's Ctrl-C neither kills it mid-step (the parent finishes the iteration with
it before stopping) nor prints its traceback; it exits, quietly, when the parent's pipe closes.
"""
from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import threading
import traceback

__all__ = ["SupervisedWorker", "WorkerError", "WorkerExited"]


class WorkerError(RuntimeError):
    """The loop raised in the worker process; the message carries its traceback."""


class WorkerExited(WorkerError):
    """The worker process exited (or could not start) twice in one call; the caller may run the
    loop itself, since the inputs it sent are unchanged."""


# what a dead child looks like from here: a broken or closed pipe, or a message cut short
_DEAD = (OSError, EOFError, ValueError, pickle.UnpicklingError)


class SupervisedWorker:
    """Runs `packed_adam_loop(*args)` in a child process: `run(*args)` returns the updated
    (theta, exp_avg, exp_avg_sq, losses). threads: torch CPU threads in the child (as the
    parent's, for bitwise-equal results). The child starts at construction (importing torch
    takes seconds) and exits on `close()` or when this process ends (its pipe closes)."""

    def __init__(self, threads: int = 1):
        if threads < 1:
            raise ValueError(f"threads: must be >= 1, got {threads}")
        self.threads = int(threads)
        self._lock = threading.Lock()
        self._proc = None
        self._start()

    def _start(self) -> None:
        to_child_r, to_child_w = os.pipe()
        from_child_r, from_child_w = os.pipe()
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "dgps.policy.worker", str(to_child_r), str(from_child_w), str(self.threads)],
            pass_fds=(to_child_r, from_child_w), stdin=subprocess.DEVNULL,
            process_group=0)  # out of the terminal's foreground group: Ctrl-C goes to the parent only
        os.close(to_child_r)
        os.close(from_child_w)
        self._send = os.fdopen(to_child_w, "wb")
        self._recv = os.fdopen(from_child_r, "rb")

    def _call(self, args):
        pickle.dump(args, self._send, protocol=pickle.HIGHEST_PROTOCOL)
        self._send.flush()
        return pickle.load(self._recv)

    def run(self, *args):
        """`packed_adam_loop(*args)` in the child: (theta, exp_avg, exp_avg_sq, losses)."""
        return self._run(args)

    def run_stacked(self, *args):
        """`stacked_adam_loop(*args)` in the child (R networks at once): (theta, exp_avg, exp_avg_sq,
        losses), each [R, ...]."""
        return self._run(("stacked", args))

    def _run(self, args):
        with self._lock:
            try:
                out = self._call(args)
            except _DEAD:  # the child died (or an earlier call closed its pipes): one fresh one
                self._close_pipes()
                code = self._proc.wait()
                self._start()
                try:
                    out = self._call(args)
                except _DEAD as e:
                    self._close_pipes()
                    raise WorkerExited(f"supervised worker exited (code {self._proc.wait()}, "
                                       f"before that {code})") from e
        if isinstance(out, str):
            raise WorkerError("supervised worker failed:\n" + out)
        return out

    def _close_pipes(self) -> None:
        for f in (self._send, self._recv):
            try:
                f.close()
            except OSError:
                pass

    def close(self) -> None:
        if self._proc is None:
            return
        self._close_pipes()
        try:
            self._proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._proc = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _serve(recv_fd: int, send_fd: int, threads: int) -> None:
    import torch  # local: the child starts on this module alone; torch loads while the parent samples

    from dgps.policy.packed_adam import packed_adam_loop, stacked_adam_loop

    torch.set_num_threads(threads)
    recv, send = os.fdopen(recv_fd, "rb"), os.fdopen(send_fd, "wb")
    while True:
        try:
            args = pickle.load(recv)
        except (EOFError, OSError, pickle.UnpicklingError):  # the parent closed the pipe or exited
            return
        try:
            if isinstance(args[0], str):  # ("stacked", args): R networks, the same ops scripted
                args = args[1]
                losses = stacked_adam_loop(*args, scripted=True)
            else:
                losses = packed_adam_loop(*args, scripted=True)  # the GIL is this process's alone
            theta, exp_avg, exp_avg_sq = args[0], args[1], args[2]
            out = (theta, exp_avg, exp_avg_sq, losses)
        except Exception:  # noqa: BLE001 - reported to the parent, which raises it
            out = traceback.format_exc()
        try:
            pickle.dump(out, send, protocol=pickle.HIGHEST_PROTOCOL)
            send.flush()
        except OSError:  # the parent exited mid-step (stopped by Ctrl-C): nobody to answer
            try:
                send.close()  # now, quietly: at exit the unflushed bytes would fail again, noisily
            except OSError:
                pass
            return


if __name__ == "__main__":
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # before torch's import: see the module docstring
    _serve(int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]))
