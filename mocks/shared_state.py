"""A small cross-process joint state: the simulated controller publishes its TRUE joints here.

A simulated camera in the station process renders from the robot's true pose, while the driver
only ever sees what the controller reports (encoder noise, its own nominal model). The controller
runs in its own process, so the truth crosses over a named POSIX shared-memory block with a fixed
layout (native byte order, 8-byte aligned):

    offset  size   field
    0       4      magic b"SJS1"
    4       4      n (uint32): number of joints
    8       8      seq (uint64): seqlock counter, odd while a write is in progress
    16      8      t_sim (float64): the controller's clock when written, s
    24      8      flags (uint64): FLAG_* bits below
    32      8n     q (float64[n]): true joint positions, rad
    32+8n   8n     qd (float64[n]): true joint velocities, rad/s

One writer (the controller's cycle), any number of readers. Readers retry while a write is in
progress, so a read never mixes two cycles.
"""

from __future__ import annotations

import mmap
import os
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing import shared_memory

import numpy as np
from numpy.typing import ArrayLike, NDArray

try:  # POSIX shared memory without the resource tracker for attachers (see SharedJointState.attach)
    import _posixshmem  # type: ignore[import-not-found]
except ImportError:  # pragma: no cover - non-POSIX
    _posixshmem = None

F64 = NDArray[np.float64]

MAGIC = b"SJS1"
HEADER = struct.Struct("=4sIQdQ")  # magic, n, seq, t_sim, flags
HEADER_SIZE = 32
_SEQ_OFF, _T_OFF, _FLAGS_OFF = 8, 16, 24

FLAG_MOVING = 1 << 0
FLAG_PROTECTIVE_STOP = 1 << 1
FLAG_EMERGENCY_STOP = 1 << 2
FLAG_PROGRAM_RUNNING = 1 << 3
FLAG_POWERED = 1 << 4  # robot mode RUNNING (powered, brakes released)


def block_size(n: int) -> int:
    """Bytes of the shared block for n joints."""
    return HEADER_SIZE + 16 * n


def _mapped(shm: shared_memory.SharedMemory) -> memoryview:
    """The block's buffer (None only once the block is closed)."""
    if shm.buf is None:
        raise ValueError(f"shared block {shm.name!r} is closed")
    return shm.buf


@dataclass(frozen=True)
class JointSample:
    """One consistent read: q (n,) rad, qd (n,) rad/s, seq (even), t_sim s, flags bits."""

    q: F64
    qd: F64
    seq: int
    t_sim: float
    flags: int


class SharedJointState:
    """Named shared joint state. ``create`` (owner, unlinks) or ``attach`` (reader or writer)."""

    def __init__(
        self,
        name: str,
        n: int,
        buf: memoryview,
        closer: Callable[[], None],
        owner: bool,
        shm: shared_memory.SharedMemory | None = None,
    ) -> None:
        self.name = name
        self.n = n
        self._buf = buf
        self._closer: Callable[[], None] | None = closer  # None once closed
        self._owner = owner
        self._shm = shm
        self._q = np.ndarray((n,), np.float64, buffer=buf, offset=HEADER_SIZE)
        self._qd = np.ndarray((n,), np.float64, buffer=buf, offset=HEADER_SIZE + 8 * n)

    # ------------------------------------------------------------------ construction

    @classmethod
    def create(cls, name: str, n: int, q0: ArrayLike | None = None) -> SharedJointState:
        """Create the named block for n joints (FileExistsError if it exists); q0 (n,) rad initial."""
        if n <= 0:
            raise ValueError(f"n must be > 0, got {n}")
        shm = shared_memory.SharedMemory(name=name, create=True, size=block_size(n))
        buf = _mapped(shm)
        HEADER.pack_into(buf, 0, MAGIC, n, 0, 0.0, 0)
        self = cls(name, n, buf, shm.close, True, shm)
        if q0 is not None:
            self.write(q0, np.zeros(n))
        return self

    @classmethod
    def attach(cls, name: str, timeout_s: float = 0.0) -> SharedJointState:
        """Attach to an existing block (waits up to timeout_s for it to appear).

        Attaching maps the block directly instead of through ``multiprocessing.shared_memory``,
        whose resource tracker (Python < 3.13) would unlink the owner's block when an attaching
        process exits.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fd = _posixshmem.shm_open("/" + name, os.O_RDWR, mode=0o600) if _posixshmem else None
                break
            except FileNotFoundError:
                if time.monotonic() >= deadline:
                    raise FileNotFoundError(f"no shared joint state named {name!r}") from None
                time.sleep(0.01)
        if fd is None:  # pragma: no cover - non-POSIX fallback (tracker caveat applies)
            shm = shared_memory.SharedMemory(name=name)
            buf, closer = _mapped(shm), shm.close
        else:
            try:
                size = os.fstat(fd).st_size
                mm = mmap.mmap(fd, size)
            finally:
                os.close(fd)
            buf = memoryview(mm)

            def closer() -> None:
                buf.release()
                mm.close()

        magic, n = struct.unpack_from("=4sI", buf, 0)
        if magic != MAGIC or block_size(n) > len(buf):
            raise ValueError(f"shared block {name!r} is not a joint state (magic {magic!r}, n {n})")
        return cls(name, int(n), buf, closer, False)

    # ------------------------------------------------------------------ access

    def write(self, q: ArrayLike, qd: ArrayLike, t_sim: float = 0.0, flags: int = 0) -> None:
        """Publish q (n,) rad, qd (n,) rad/s, the controller clock t_sim s and FLAG_* bits."""
        q = np.asarray(q, np.float64).reshape(self.n)
        qd = np.asarray(qd, np.float64).reshape(self.n)
        seq = struct.unpack_from("=Q", self._buf, _SEQ_OFF)[0]
        struct.pack_into("=Q", self._buf, _SEQ_OFF, seq + 1)  # odd: write in progress
        self._q[:] = q
        self._qd[:] = qd
        struct.pack_into("=dQ", self._buf, _T_OFF, float(t_sim), int(flags))
        struct.pack_into("=Q", self._buf, _SEQ_OFF, seq + 2)

    def sample(self, timeout_s: float = 0.1) -> JointSample:
        """A consistent snapshot (retries while the writer is mid-write)."""
        deadline = time.monotonic() + timeout_s
        while True:
            s1 = struct.unpack_from("=Q", self._buf, _SEQ_OFF)[0]
            if s1 % 2 == 0:
                q = self._q.copy()
                qd = self._qd.copy()
                t_sim, flags = struct.unpack_from("=dQ", self._buf, _T_OFF)
                s2 = struct.unpack_from("=Q", self._buf, _SEQ_OFF)[0]
                if s1 == s2:
                    return JointSample(q, qd, int(s1), float(t_sim), int(flags))
            if time.monotonic() > deadline:
                raise TimeoutError(f"shared joint state {self.name!r}: writer stuck mid-write")

    def read(self) -> tuple[F64, F64]:
        """(q, qd): (n,) rad and (n,) rad/s, as last published."""
        s = self.sample()
        return s.q, s.qd

    def close(self) -> None:
        """Unmap (the block stays for others until the owner unlinks it)."""
        if self._closer is None:
            return
        # numpy views keep the buffer exported; drop them before releasing the mapping.
        self._q = self._qd = None  # type: ignore[assignment]
        closer, self._closer = self._closer, None
        closer()

    def unlink(self) -> None:
        """Remove the name (owner only; attachers may not)."""
        if not self._owner:
            raise PermissionError(f"shared joint state {self.name!r}: only its creator unlinks it")
        if self._shm is not None:
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass

    def __enter__(self) -> SharedJointState:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
        if self._owner:
            self.unlink()
