"""kombu's filesystem transport (the embedded broker) with its exchange tables safe between processes.

kombu creates ``control/<exchange>.exchange`` by opening it for writing and only then locking it, so a second
process that binds or routes in that moment reads an empty file and fails with a JSONDecodeError. When
``puppeteer3d serve`` starts its workers together that killed one of them at random ("Unrecoverable error"), and
its queue was never consumed. Here every read and write of the tables holds one lock file of the control folder.
"""
from __future__ import annotations

import fcntl
from contextlib import contextmanager

from kombu.transport import TRANSPORT_ALIASES, filesystem

ALIAS = "p3dfs"


class Channel(filesystem.Channel):
    @contextmanager
    def _tables_locked(self, mode: int):
        self.control_folder.mkdir(parents=True, exist_ok=True)
        with open(self.control_folder / ".tables.lock", "a") as f:
            fcntl.flock(f.fileno(), mode)
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    def get_table(self, exchange):
        with self._tables_locked(fcntl.LOCK_SH):
            return super().get_table(exchange)

    def _queue_bind(self, exchange, routing_key, pattern, queue):
        with self._tables_locked(fcntl.LOCK_EX):
            return super()._queue_bind(exchange, routing_key, pattern, queue)


class Transport(filesystem.Transport):
    Channel = Channel


TRANSPORT_ALIASES.setdefault(ALIAS, f"{__name__}:Transport")
