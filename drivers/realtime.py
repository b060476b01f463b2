"""Real-time scheduling for a driver's cycle loop: SCHED_FIFO and memory locking, when permitted.

A real-time link (KUKA RSI's 4 ms reply budget) misses its deadline when ordinary load delays the
loop or when a page fault stalls it. On Linux the loop's thread can run under ``SCHED_FIFO`` (it
then preempts every normal process) and the process can lock its memory (``mlockall``: no page
faults). Both need privileges (root, CAP_SYS_NICE / CAP_IPC_LOCK, or an ``rtprio`` / ``memlock``
limit in /etc/security/limits.conf); ``make_realtime`` tries both and says plainly what it got.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform
import socket
import struct
import sys
import threading
from dataclasses import dataclass

_MCL_CURRENT, _MCL_FUTURE = 1, 2
_HOW_TO = ("run the station as root, or give its user an rtprio and memlock limit "
           "(/etc/security/limits.conf) or CAP_SYS_NICE and CAP_IPC_LOCK")


@dataclass(frozen=True)
class RealtimeStatus:
    """What a real-time request got. priority: the SCHED_FIFO priority asked for (0: none asked);
    scheduler / memory_locked: granted; detail: one plain sentence for the operator."""

    priority: int
    scheduler: bool
    memory_locked: bool
    detail: str

    @property
    def granted(self) -> bool:
        """SCHED_FIFO granted (and memory locked where it was asked for: see ``detail``)."""
        return self.priority > 0 and self.scheduler and "refused" not in self.detail

    def to_dict(self) -> dict[str, object]:
        return {"priority": self.priority, "scheduler": self.scheduler, "memory_locked": self.memory_locked,
                "detail": self.detail}

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> RealtimeStatus:
        priority = d["priority"]
        if not isinstance(priority, (int, float, str)):
            raise ValueError(f"realtime status: priority {priority!r} is not a number")
        return cls(int(priority), bool(d["scheduler"]), bool(d["memory_locked"]), str(d["detail"]))


def not_requested(what: str) -> RealtimeStatus:
    return RealtimeStatus(0, False, False, f"{what} runs at normal priority (realtime_priority = 0)")


def make_realtime(priority: int, what: str, lock_memory: bool = True, cpu: int | None = None) -> RealtimeStatus:
    """Put the CALLING thread under SCHED_FIFO at ``priority`` (1..99), pin it to ``cpu`` (None:
    not pinned) and lock the process's memory (current and future pages). Never raises: the status
    says what was granted."""
    if priority <= 0:
        return not_requested(what)
    pinned = ""
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})  # Linux: this thread only
            pinned = f", pinned to CPU {cpu}"
        except (OSError, AttributeError, ValueError) as e:
            pinned = f", not pinned to CPU {cpu} ({_why(e)})"
    refused: list[str] = []
    sched = False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))  # Linux: this thread only
        sched = os.sched_getscheduler(0) == os.SCHED_FIFO
    except (OSError, AttributeError, ValueError) as e:
        refused.append(f"SCHED_FIFO priority {priority} refused ({_why(e)})")
    locked = False
    if lock_memory:
        err = _mlockall()
        if err is None:
            locked = True
        else:
            refused.append(f"memory locking refused ({err})")
    kernel = _kernel_note()
    if not refused:
        locked_txt = ", memory locked" if lock_memory else ""
        return RealtimeStatus(priority, sched, locked,
                              f"{what}: real-time, SCHED_FIFO priority {priority}{locked_txt}{pinned}{kernel}")
    return RealtimeStatus(priority, sched, locked,
                          f"{what}: NOT real-time: " + "; ".join(refused) + f"; {_HOW_TO}{pinned}{kernel}")


def kernel_preemption() -> str | None:
    """The running kernel's preemption model: "rt" (PREEMPT_RT), "full", "lazy", "voluntary" or
    "none"; None when it cannot be told. With "none" or "voluntary" a SCHED_FIFO thread that wakes
    up waits until the task on its CPU leaves the kernel or reaches a preemption point."""
    try:
        with open("/sys/kernel/debug/sched/preempt") as f:  # "none voluntary (full) lazy": the one in use
            for word in f.read().split():
                if word.startswith("(") and word.endswith(")"):
                    return word[1:-1]
    except OSError:
        pass
    version = os.uname().version
    if "PREEMPT_RT" in version:
        return "rt"
    try:
        with open("/proc/cmdline") as f:
            for arg in f.read().split():
                if arg.startswith("preempt="):
                    return arg.split("=", 1)[1]
    except OSError:
        pass
    if "PREEMPT_DYNAMIC" in version:
        return _config_preempt()
    if "PREEMPT " in version + " ":
        return "full"
    return None


def _config_preempt() -> str | None:
    """A PREEMPT_DYNAMIC kernel's default model, from its build configuration when it ships one."""
    import gzip

    try:
        with gzip.open("/proc/config.gz", "rt") as f:
            for line in f:
                for model, key in (("none", "CONFIG_PREEMPT_NONE=y"), ("voluntary", "CONFIG_PREEMPT_VOLUNTARY=y"),
                                   ("full", "CONFIG_PREEMPT=y"), ("lazy", "CONFIG_PREEMPT_LAZY=y")):
                    if line.strip() == key:
                        return model
    except OSError:
        pass
    return None


def _kernel_note() -> str:
    model = kernel_preemption()
    if model in ("none", "voluntary"):
        return (f"; the kernel is not fully preemptible (preempt={model}): a wake-up can wait for another task's "
                "kernel work; boot with preempt=full or use a PREEMPT_RT kernel")
    return ""


def probe(priority: int, what: str) -> RealtimeStatus:
    """Whether SCHED_FIFO at ``priority`` would be granted to a thread of this process, tried on a
    throw-away thread (the caller's own scheduling is untouched; memory is not locked)."""
    if priority <= 0:
        return not_requested(what)
    out: list[RealtimeStatus] = []
    t = threading.Thread(target=lambda: out.append(make_realtime(priority, what, lock_memory=False)), daemon=True)
    t.start()
    t.join(5.0)
    return out[0] if out else RealtimeStatus(priority, False, False, f"{what}: could not be checked")


# Kernel receive timestamps: SO_TIMESTAMPNS (SO_TIMESTAMPNS_OLD, a struct timespec of C longs per
# datagram in the ancillary data) where its value is the generic Linux one; Python does not name it.
SO_TIMESTAMPNS = 35 if sys.platform == "linux" and platform.machine() in (
    "x86_64", "aarch64", "arm64", "riscv64", "i386", "i686", "armv7l") else 0
TIMESPEC = struct.Struct("@ll")


def enable_rx_timestamps(sock: socket.socket) -> bool:
    """Ask the kernel to stamp each datagram ``sock`` receives with its arrival time (CLOCK_REALTIME,
    read with ``recvmsg``): a latency measured from it includes the wake-up of the receiving thread."""
    if not SO_TIMESTAMPNS:
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def _why(e: BaseException) -> str:
    if isinstance(e, PermissionError):
        return "not permitted"
    return str(e) or type(e).__name__


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name, use_errno=True) if name else None
    except OSError:
        return None


def _mlockall() -> str | None:
    """mlockall(MCL_CURRENT | MCL_FUTURE); None when granted, else why not."""
    libc = _libc()
    if libc is None or not hasattr(libc, "mlockall"):
        return "no mlockall on this system"
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
        return None
    errno = ctypes.get_errno()
    return "not permitted" if errno in (1, 12) else os.strerror(errno)
