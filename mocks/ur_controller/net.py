"""Socket helpers of the simulator's servers."""

from __future__ import annotations

import socket


def hard_close(s: socket.socket) -> None:
    try:
        s.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    try:
        s.close()
    except OSError:
        pass
