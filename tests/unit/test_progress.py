"""Progress bars show on a terminal and keep out of pipes and logs."""

from __future__ import annotations

import fcntl
import io
import os
import struct
import termios

from shared.progress import progress_bar


def test_off_when_not_a_terminal() -> None:
    sink = io.StringIO()
    with progress_bar(3, "scenes", file=sink) as bar:
        assert bar.disable  # (tqdm sets it on close too: asked inside)
        for _ in range(3):
            bar.update(1)
    assert sink.getvalue() == ""


def test_on_when_a_terminal() -> None:
    master, slave = os.openpty()
    # A terminal 80 columns wide (a fresh pty says 0, and the bar fits itself to the width).
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 80, 0, 0))
    try:
        with os.fdopen(slave, "w", closefd=True) as tty, progress_bar(3, "scenes", file=tty) as bar:
            assert not bar.disable
            for _ in range(3):
                bar.update(1)
        chunks = []
        while True:  # until the closed slave side reads as EIO
            try:
                chunk = os.read(master, 65536)
            except OSError:
                break
            if not chunk:
                break
            chunks.append(chunk)
        shown = b"".join(chunks).decode(errors="replace")
    finally:
        os.close(master)
    assert "scenes" in shown and "3/3" in shown, shown
