"""kernels/tagged_positions.py on CPU: the word layout, the version check, the stale-read limit (the CUDA
form differs only in its PTX load and store instructions; benchmarks/gpu/check_solver.py compares the
dataflow shared kernel against the CPU)."""

import numpy as np
import warp as wp

from decafsim.kernels.tagged_positions import (SPIN_LIMIT, publish_version, tagged_element_positions, tagged_load,
                                               tagged_store, wait_version)

wp.init()


@wp.kernel
def _store(buf: wp.array[wp.uint64], n: int, idx: wp.array[wp.int32], ver: wp.array[wp.int32], p: wp.array[wp.vec3]):
    k = wp.tid()
    tagged_store(buf, n, idx[k], ver[k], p[k])


@wp.kernel
def _load(buf: wp.array[wp.uint64], n: int, idx: wp.array[wp.int32], ver: wp.array[wp.int32], out: wp.array[wp.vec4]):
    k = wp.tid()
    out[k] = tagged_load(buf, n, idx[k], ver[k])


@wp.kernel
def _element(buf: wp.array[wp.uint64], n: int, e: wp.vec4i, ver: int, sync: wp.array[wp.int32], out: wp.array[wp.vec3]):
    x1, x2, x3, x4 = tagged_element_positions(buf, n, e, ver, sync)
    out[0] = x1
    out[1] = x2
    out[2] = x3
    out[3] = x4


def _arr(x, dt):
    return wp.array(np.asarray(x), dtype=dt, device="cpu")


def _run_store(buf, n, idx, ver, p):
    wp.launch(_store, dim=len(idx), inputs=[buf, n, _arr(idx, wp.int32), _arr(ver, wp.int32), _arr(p, wp.vec3)],
              device="cpu")


def _run_load(buf, n, idx, ver):
    out = wp.zeros(len(idx), dtype=wp.vec4, device="cpu")
    wp.launch(_load, dim=len(idx), inputs=[buf, n, _arr(idx, wp.int32), _arr(ver, wp.int32), out], device="cpu")
    return out.numpy()


def test_words_hold_the_float_bits_and_the_version_in_the_versions_half():
    n = 5
    buf = wp.zeros(8 * n, dtype=wp.uint64, device="cpu")
    p = np.array([[0.1, -2.5e-3, 7.0], [1e-30, -0.0, 3.25]], np.float32)
    _run_store(buf, n, [3, 1], [6, 7], p)
    w = buf.numpy().reshape(2, n, 4)
    for (i, v, half), row in zip([(3, 6, 0), (1, 7, 1)], p):
        got = w[half, i, :3]
        assert np.array_equal((got >> 32).astype(np.uint32), np.full(3, v, np.uint32)), (i, v, got >> 32)
        assert np.array_equal((got & 0xFFFFFFFF).astype(np.uint32), row.view(np.uint32)), (i, got, row.view(np.uint32))
    assert not w[1, 3].any() and not w[0, 1].any() and not w[:, [0, 2, 4]].any(), "a store wrote outside its slot"


def test_load_gives_the_bits_back_at_its_version_only():
    n = 4
    buf = wp.zeros(8 * n, dtype=wp.uint64, device="cpu")
    p = np.array([[0.5, -1.0 / 3.0, 2e-7]], np.float32)
    _run_store(buf, n, [2], [11], p)
    r = _run_load(buf, n, [2, 2, 2, 2], [11, 13, 9, 12])
    assert np.array_equal(r[0, :3].view(np.uint32), p[0].view(np.uint32)) and r[0, 3] == 1.0, r[0]
    # 13 and 9 share the half of 11 (two versions apart): stale; 12 is the other half, never written
    assert list(r[1:, 3]) == [0.0, 0.0, 0.0], r[:, 3]
    # version 12 written: 11 stays readable beside it, then 13 overwrites 11
    _run_store(buf, n, [2, 2], [12, 13], np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], np.float32))
    r = _run_load(buf, n, [2, 2, 2], [11, 12, 13])
    assert list(r[:, 3]) == [0.0, 1.0, 1.0], r
    assert np.array_equal(r[1:, :3], [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]), r


def test_versions_wrap_around_32_bits():
    n = 2
    buf = wp.zeros(8 * n, dtype=wp.uint64, device="cpu")
    top = np.iinfo(np.int32).max
    _run_store(buf, n, [0, 0], [top, np.iinfo(np.int32).min], np.array([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]], np.float32))
    r = _run_load(buf, n, [0, 0], [top, np.iinfo(np.int32).min])
    assert list(r[:, 3]) == [1.0, 1.0] and list(r[:, 0]) == [1.0, 2.0], r


def test_element_positions_wait_only_for_the_vertices_the_element_has():
    n = 6
    buf = wp.zeros(8 * n, dtype=wp.uint64, device="cpu")
    sync = wp.zeros(2, dtype=wp.int32, device="cpu")
    out = wp.zeros(4, dtype=wp.vec3, device="cpu")
    p = np.arange(18, dtype=np.float32).reshape(6, 3) * 0.01
    _run_store(buf, n, [1, 4, 2, 5], [3, 3, 3, 3], p[[1, 4, 2, 5]])
    _run_store(buf, n, [0], [1], p[[0]])  # vertex 0 (a stretch element's placeholder index) two versions behind
    wp.launch(_element, dim=1, inputs=[buf, n, wp.vec4i(1, 4, -1, -1), 3, sync, out], device="cpu")
    assert np.array_equal(out.numpy(), np.vstack([p[1], p[4], np.zeros((2, 3))])) and sync.numpy()[1] == 0, out.numpy()
    wp.launch(_element, dim=1, inputs=[buf, n, wp.vec4i(1, 4, 2, 5), 3, sync, out], device="cpu")
    assert np.array_equal(out.numpy(), p[[1, 4, 2, 5]]) and sync.numpy()[1] == 0, out.numpy()


def test_a_version_that_never_comes_sets_the_flag_instead_of_hanging():
    n = 3
    buf = wp.zeros(8 * n, dtype=wp.uint64, device="cpu")
    sync = wp.zeros(2, dtype=wp.int32, device="cpu")
    out = wp.zeros(4, dtype=wp.vec3, device="cpu")
    _run_store(buf, n, [0, 1], [5, 3], np.ones((2, 3), np.float32))  # vertex 1 is stale at version 5
    wp.launch(_element, dim=1, inputs=[buf, n, wp.vec4i(0, 1, -1, -1), 5, sync, out], device="cpu")
    assert sync.numpy()[1] == 1, f"after {SPIN_LIMIT} stale reads the flag is {sync.numpy()[1]}"


@wp.kernel
def _wait(flags: wp.array[wp.int32], i: int, ver: int, limit: int, sync: wp.array[wp.int32]):
    wait_version(flags, i, ver, limit, sync)


@wp.kernel
def _publish(flags: wp.array[wp.int32], i: int, ver: int):
    publish_version(flags, i, ver)


def test_a_block_waits_for_its_neighbours_version_or_the_next_one():
    flags = wp.zeros(3, dtype=wp.int32, device="cpu")
    sync = wp.zeros(2, dtype=wp.int32, device="cpu")
    wp.launch(_publish, dim=1, inputs=[flags, 1, 8], device="cpu")
    assert list(flags.numpy()) == [0, 8, 0], flags.numpy()
    for ver, late in ((8, 0), (7, 0), (9, 1), (6, 1)):  # 8 is ver or ver + 1 only for 8 and 7
        sync.zero_()
        wp.launch(_wait, dim=1, inputs=[flags, 1, ver, 1000, sync], device="cpu")
        assert sync.numpy()[1] == late, f"flag 8, waiting for {ver}: timed-out flag {sync.numpy()[1]}, expected {late}"
    wp.launch(_publish, dim=1, inputs=[flags, 2, np.iinfo(np.int32).min], device="cpu")
    sync.zero_()
    wp.launch(_wait, dim=1, inputs=[flags, 2, np.iinfo(np.int32).max, 1000, sync], device="cpu")  # across the wrap
    assert sync.numpy()[1] == 0, sync.numpy()
