"""The embedded (filesystem) broker when several processes bind queues at the same moment, as the workers of
``puppeteer3d serve`` do at start: none may fail, and every binding must be kept."""
from __future__ import annotations

import json
import multiprocessing as mp

import pytest

EXCHANGES = 100


def _bind(transport: str, folder: str, queue: str, barrier) -> None:
    from kombu import Connection, Exchange, Queue

    import workers.filesystem_broker  # noqa: F401  registers the transport's alias

    options = {"data_folder_in": f"{folder}/queue", "data_folder_out": f"{folder}/queue",
               "control_folder": f"{folder}/control"}
    with Connection(f"{transport}://", transport_options=options) as conn:
        channel = conn.channel()
        barrier.wait()
        for e in range(EXCHANGES):  # every new exchange table is a race between all the processes
            Queue(queue, Exchange(f"jobs{e}", "direct"), routing_key=queue, channel=channel).declare()


def bind_together(transport: str, folder, n: int) -> list[int]:
    """Exit codes of n processes that bind n queues to the same EXCHANGES new exchanges at once."""
    (folder / "queue").mkdir(parents=True)
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(n)
    procs = [ctx.Process(target=_bind, args=(transport, str(folder), f"q{i}", barrier)) for i in range(n)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    return [p.exitcode for p in procs]


def test_workers_binding_at_once_all_survive_and_all_bindings_are_kept(tmp_path):
    from workers.filesystem_broker import ALIAS

    assert bind_together(ALIAS, tmp_path, 6) == [0] * 6
    for e in range(EXCHANGES):
        table = json.loads((tmp_path / "control" / f"jobs{e}.exchange").read_text())
        assert sorted(q[2] for q in table) == [f"q{i}" for i in range(6)]
