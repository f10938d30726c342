"""The sim camera's renderer in a worker process under normal scheduling (sim_backend.render_process)."""
import os
import threading

import numpy as np
import pytest
from fifo import fifo_permitted

from sim_backend.render_process import ProcessRenderer
from sim_backend.scene_render import Placement, render_scene


PLACEMENTS = [Placement("gear6", (180.0, 200.0), 30.0), Placement("bracket", (320.0, 260.0), -75.0, True)]
OPTIONS = {"mm_per_px": 1.0, "background": "light", "light_gradient": 0.1, "noise_sigma": 2.0, "seed": 7}


def test_renders_what_render_scene_renders_in_another_process():
    renderer = ProcessRenderer()
    try:
        got = renderer(PLACEMENTS, (500, 400), **OPTIONS)
        want = render_scene(PLACEMENTS, (500, 400), **OPTIONS)
        assert np.array_equal(got.image, want.image)
        assert got.truth == want.truth
        pids = [p.pid for p in renderer._pool._processes.values()]
        assert len(pids) == 1 and pids[0] != os.getpid()
        with pytest.raises(KeyError):  # what render_scene raises reaches the caller
            renderer([Placement("no-such-part", (0.0, 0.0))], (50, 50))
        assert renderer(PLACEMENTS[:1], (200, 200), **OPTIONS).image.shape == (200, 200)  # worker still serves
    finally:
        renderer.close()
        renderer.close()  # twice is safe


@pytest.mark.skipif(not fifo_permitted(), reason="SCHED_FIFO not permitted here")
def test_worker_runs_normally_when_started_from_a_real_time_thread():
    from drivers.cia402.realtime import demote_current_thread, promote_current_thread

    made = []

    def start():
        promote_current_thread(20)  # as the cell host's threads run
        made.append(ProcessRenderer())
        demote_current_thread()

    t = threading.Thread(target=start)
    t.start()
    t.join()
    renderer = made[0]
    try:
        renderer(PLACEMENTS, (100, 100), **OPTIONS)
        pid = next(iter(renderer._pool._processes.values())).pid
        assert os.sched_getscheduler(pid) == os.SCHED_OTHER
    finally:
        renderer.close()
