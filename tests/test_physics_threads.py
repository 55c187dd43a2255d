"""Physics in the threads of the API (E4): its shared spare clients and stdout redirect."""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

from mentalsim import simulation
from mentalsim.simulation import Physics

THREADS = 32


def test_32_threads_creating_and_closing_physics_leave_no_exception_and_stdout_intact(
    stacked_boxes, capfd
):
    """Every thread connects at once (the spare pool holds 2), so the redirects of stdout
    around pybullet's connect overlap, and the pool is taken from and refilled concurrently."""
    before = os.fstat(1)
    start = threading.Barrier(THREADS)

    def create_and_close():
        start.wait()
        for _ in range(4):
            with Physics(stacked_boxes) as physics:
                assert set(physics.bodies) == set(stacked_boxes.ids)

    with ThreadPoolExecutor(THREADS) as pool:
        for future in [pool.submit(create_and_close) for _ in range(THREADS)]:
            future.result()  # raises what the thread raised
    after = os.fstat(1)
    assert (after.st_dev, after.st_ino) == (before.st_dev, before.st_ino)
    os.write(1, b"fd 1 still reaches its file\n")
    print("and so does print")
    assert capfd.readouterr().out == "fd 1 still reaches its file\nand so does print\n"
    assert len(simulation._SPARE_CLIENTS) <= simulation._MAX_SPARE_CLIENTS
