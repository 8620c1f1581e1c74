"""kernels/tagged_positions.py on CPU: the word layout, the version check, the stale-read limit (the CUDA
form differs only in its PTX load and store instructions; benchmarks/gpu/check_solver.py compares the
dataflow shared kernel against the CPU)."""

import numpy as np
import warp as wp

from decafsim.kernels.tagged_positions import SPIN_LIMIT, tagged_load, tagged_store, tagged_wait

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
def _wait(buf: wp.array[wp.uint64], n: int, i: int, ver: int, sync: wp.array[wp.int32], out: wp.array[wp.vec3]):
    out[0] = tagged_wait(buf, n, i, ver, sync)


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


def test_wait_returns_the_position_of_its_version():
    n = 6
    buf = wp.zeros(8 * n, dtype=wp.uint64, device="cpu")
    sync = wp.zeros(2, dtype=wp.int32, device="cpu")
    out = wp.zeros(1, dtype=wp.vec3, device="cpu")
    p = np.array([[0.25, -0.5, 1e-3], [7.0, 8.0, 9.0]], np.float32)
    _run_store(buf, n, [4, 4], [3, 4], p)
    for ver, row in ((3, 0), (4, 1)):
        wp.launch(_wait, dim=1, inputs=[buf, n, 4, ver, sync, out], device="cpu")
        assert np.array_equal(out.numpy()[0], p[row]) and sync.numpy()[1] == 0, (ver, out.numpy(), sync.numpy())


def test_a_version_that_never_comes_sets_the_flag_instead_of_hanging():
    n = 3
    buf = wp.zeros(8 * n, dtype=wp.uint64, device="cpu")
    sync = wp.zeros(2, dtype=wp.int32, device="cpu")
    out = wp.zeros(1, dtype=wp.vec3, device="cpu")
    _run_store(buf, n, [1], [3], np.ones((1, 3), np.float32))  # vertex 1 is stale at version 5
    wp.launch(_wait, dim=1, inputs=[buf, n, 1, 5, sync, out], device="cpu")
    assert sync.numpy()[1] == 1, f"after {SPIN_LIMIT} stale reads the flag is {sync.numpy()[1]}"
