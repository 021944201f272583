import threading
import time

import numpy as np

from napari_mumatch.engine.threads import parallel_map, worker_pool


def _slow_square(x):
    time.sleep(0.002 * (5 - x % 5))  # later items finish first: the order must still hold
    return x * x, threading.current_thread().name  # names are unique per pool


def test_parallel_map_keeps_the_input_order_on_any_number_of_threads():
    serial = [x * x for x in range(20)]
    for threads in (1, 2, 3):
        assert [r for r, _ in parallel_map(_slow_square, range(20), threads)] == serial
    with worker_pool(2):
        assert [r for r, _ in parallel_map(_slow_square, range(20), 2)] == serial


def test_worker_pool_reuses_its_threads_and_leaves_none_behind():
    before = threading.active_count()
    with worker_pool(2):
        names = {n for _ in range(10) for _, n in parallel_map(_slow_square, range(6), 2)}
        assert len(names) <= 2  # ten calls, the same two threads (a pool per call starts 20)
        assert threading.current_thread().name not in names
    assert threading.active_count() == before  # the fork rule of prepare_pair still holds


def test_nested_parallel_work_inside_the_pool_completes():
    # a pool worker asking for parallel work gets its own threads instead of waiting on the
    # busy shared pool (which would deadlock)
    def outer(x):
        return sum(r for r, _ in parallel_map(_slow_square, range(x, x + 4), 2))

    done = []
    runner = threading.Thread(target=lambda: done.append(_run_nested(outer)), daemon=True)
    runner.start()
    runner.join(timeout=20)
    assert done == [[sum(y * y for y in range(x, x + 4)) for x in range(4)]]


def _run_nested(outer):
    with worker_pool(2):
        return parallel_map(outer, range(4), 2)


def test_match_gives_the_same_map_with_and_without_the_pool():
    from napari_mumatch.engine.config import Config
    from napari_mumatch.engine.match import match
    from napari_mumatch.engine.prepare import prepare
    from napari_mumatch.engine.samples import ellipsoid_mesh

    cfg = Config().replace("resample", n_vertices=300).replace("spectral", n_eigen=40).replace(
        "descriptors", n_eigen=40, n_hks=8, n_wks=8).replace("match", k=10, k_second=0, k_max=20)
    a = prepare(ellipsoid_mesh((1.0, 0.8, 0.6), subdivisions=3), cfg)
    b = prepare(ellipsoid_mesh((1.1, 0.8, 0.55), subdivisions=3), cfg)
    pooled = match(a, b, cfg.replace("match", threads=2))
    serial = match(a, b, cfg.replace("match", threads=1))
    assert np.array_equal(pooled.p2p, serial.p2p) and np.array_equal(pooled.input_map, serial.input_map)
