"""The shared-memory tiles of the persistent Jacobi kernel (kernels/xpbd_gather_shared.py) and their accessors.

:func:`shared_tiles` makes, for one compiled block size, the stores, loads and array views of the kernel's shared
tiles (without the barrier of Warp's tile element assignment: a thread reads back only what it or, after a block
barrier, its block wrote), an element's four terms into its vertices' slots (:func:`slot_store4`), a vertex's slots
summed by its group's lanes (``slot_sum``), and the collisions of one vertex (``vertex_contact``). CUDA only in
practice (the block barriers), compiled on the CPU as well.
"""

import types

import warp as wp

from decafsim.kernels.xpbd_contact import contact_mesh
from decafsim.kernels.xpbd_group import group_hand_contact
from decafsim.kernels.xpbd_lanes import group_sum3
from decafsim.kernels.xpbd_planes import needs_exact_contact, plane_push

__all__ = ["shared_tiles"]


def shared_tiles(threads: int, tile: int, capsules: int, boxes: int, ints: int, floats: int,
                 positions: int) -> types.SimpleNamespace:
    """The accessors (Warp functions) of the persistent kernel's tiles for blocks of ``threads`` threads: the
    correction tile (``tile`` vec3), the capsules (``capsules`` vec4), the hands' boxes, tables and radii (``boxes``
    vec3, ``ints`` int32, ``floats`` float), each thread's plane, mode and float slot (``threads`` each) and the
    block's own and halo positions (``positions`` vec3)."""
    T, TILE_ALL, CAPSULE_TILE, BOX_TILE, INT_TILE, FLOAT_TILE, POS_TILE = (
        int(threads), int(tile), int(capsules), int(boxes), int(ints), int(floats), int(positions))
    tile_type = wp.tile(dtype=wp.vec3, shape=(TILE_ALL,), storage="shared")
    capsule_tile = wp.tile(dtype=wp.vec4, shape=(CAPSULE_TILE,), storage="shared")
    box_tile = wp.tile(dtype=wp.vec3, shape=(BOX_TILE,), storage="shared")  # hand_lo, then hand_hi
    int_tile = wp.tile(dtype=wp.int32, shape=(INT_TILE,), storage="shared")  # capsule start, count; scene's hand start, count
    float_tile = wp.tile(dtype=float, shape=(FLOAT_TILE,), storage="shared")  # smooth, thickness
    plane_tile = wp.tile(dtype=wp.vec4, shape=(T,), storage="shared")  # each thread's copy of its vertex's plane
    mode_tile = wp.tile(dtype=wp.int32, shape=(T,), storage="shared")
    slot_tile = wp.tile(dtype=float, shape=(T,), storage="shared")
    pos_tile = wp.tile(dtype=wp.vec3, shape=(POS_TILE,), storage="shared")

    # stores into and array views of the shared tiles, without the barrier of Warp's tile assignment
    @wp.func_native("t.data.ptr[i] = v;\n")
    def capsule_store(t: capsule_tile, i: int, v: wp.vec4): ...

    @wp.func_native("return wp::array_t<wp::vec4>(t.data.ptr, n);\n")
    def capsule_view(t: capsule_tile, n: int) -> wp.array(dtype=wp.vec4): ...

    @wp.func_native("t.data.ptr[i] = v;\n")
    def box_store(t: box_tile, i: int, v: wp.vec3): ...

    @wp.func_native("return wp::array_t<wp::vec3>(t.data.ptr + offset, n);\n")
    def box_view(t: box_tile, offset: int, n: int) -> wp.array(dtype=wp.vec3): ...

    @wp.func_native("t.data.ptr[i] = v;\n")
    def int_store(t: int_tile, i: int, v: int): ...

    @wp.func_native("return wp::array_t<int>(t.data.ptr + offset, n);\n")
    def int_view(t: int_tile, offset: int, n: int) -> wp.array(dtype=wp.int32): ...

    @wp.func_native("t.data.ptr[i] = v;\n")
    def float_store(t: float_tile, i: int, v: float): ...

    @wp.func_native("return wp::array_t<float>(t.data.ptr + offset, n);\n")
    def float_view(t: float_tile, offset: int, n: int) -> wp.array(dtype=float): ...

    # each thread's own slot of the plane tiles (it reads back only what it wrote: no barrier); the planes live in
    # shared memory, not registers, which the kernel's cap already spills
    @wp.func_native("t.data.ptr[i] = v;\n")
    def plane_store(t: plane_tile, i: int, v: wp.vec4): ...

    @wp.func_native("return t.data.ptr[i];\n")
    def plane_load(t: plane_tile, i: int) -> wp.vec4: ...

    @wp.func_native("t.data.ptr[i] = v;\n")
    def mode_store(t: mode_tile, i: int, v: int): ...

    @wp.func_native("t.data.ptr[i] = v;\n")
    def float_slot_store(t: slot_tile, i: int, v: float): ...

    @wp.func_native("return t.data.ptr[i];\n")
    def float_slot_load(t: slot_tile, i: int) -> float: ...

    @wp.func_native("return t.data.ptr[i];\n")
    def mode_load(t: mode_tile, i: int) -> int: ...

    # element access without the barrier that Warp's tile element assignment adds
    @wp.func_native("auto& e = t.data.ptr[i];\ne[0] = v[0];\ne[1] = v[1];\ne[2] = v[2];\n")
    def tile_store(t: tile_type, i: int, v: wp.vec3): ...

    @wp.func_native("return t.data.ptr[i];\n")
    def tile_load(t: tile_type, i: int) -> wp.vec3: ...

    @wp.func_native("auto& e = t.data.ptr[i];\ne[0] = v[0];\ne[1] = v[1];\ne[2] = v[2];\n")
    def pos_store(t: pos_tile, i: int, v: wp.vec3): ...

    @wp.func_native("return t.data.ptr[i];\n")
    def pos_load(t: pos_tile, i: int) -> wp.vec3: ...

    @wp.func
    def pos_at(t: pos_tile, i: int):
        if i < 0:
            return wp.vec3(0.0, 0.0, 0.0)
        return pos_load(t, i)

    @wp.func
    def slot_store4(t: tile_type, off: int, slot: wp.vec4i, d1: wp.vec3, d2: wp.vec3, d3: wp.vec3, d4: wp.vec3):
        # an element's four terms into its vertices' slots of the tile (slot -1: another block's vertex)
        if slot[0] >= 0:
            tile_store(t, off + slot[0], d1)
        if slot[1] >= 0:
            tile_store(t, off + slot[1], d2)
        if slot[2] >= 0:
            tile_store(t, off + slot[2], d3)
        if slot[3] >= 0:
            tile_store(t, off + slot[3], d4)

    @wp.func
    def slot_sum(t: tile_type, off: int, j0: int, j1: int, lane: int, lanes: int):
        # the vertex's slots j0..j1 summed over its group's lanes (every lane gets the same bits)
        d = wp.vec3(0.0, 0.0, 0.0)
        for j in range(j0 + lane, j1, lanes):
            d = d + tile_load(t, off + j)
        return group_sum3(d, lanes)

    @wp.func
    def vertex_contact(p: wp.vec3, ac: float, sr: int, held: float, pl: wp.vec4, pmode: int, active: bool, vi: int,
                       scene: int, lane: int, lanes: int, cbase: int, s_hand_start: wp.array[wp.int32],
                       s_hand_count: wp.array[wp.int32], h_cap_start: wp.array[wp.int32],
                       h_cap_count: wp.array[wp.int32], h_smooth: wp.array[float], h_thick: wp.array[float],
                       h_lo: wp.array[wp.vec3], h_hi: wp.array[wp.vec3], caps: wp.array[wp.vec4], mesh: wp.uint64,
                       mesh_thickness: float, mesh_max_dist: float, mesh_rest: wp.array[wp.vec3],
                       mesh_clearance: wp.array[float]):
        # vertex_correction's collisions (Eq. 19) of a free vertex: the substep's hand plane, or rarely the exact
        # hand contact (the hands' boxes from shared memory), then the mesh; ``held`` (the warm start's held push)
        # is added to a plane contact's removed depth
        if pmode >= 0:
            dp, removed = plane_push(p, pl)
            if removed != 0.0:
                p = p + dp
                ac = ac + removed + held
                sr = pmode
        elif active and needs_exact_contact(p, pl, pmode):
            dp, dacc, sr = group_hand_contact(p, sr, scene, lane, lanes, cbase, s_hand_start, s_hand_count, h_cap_start,
                                              h_cap_count, h_smooth, h_thick, h_lo, h_hi, caps)
            p = p + dp
            ac = ac + dacc
        if mesh != wp.uint64(0) and wp.length(p - mesh_rest[vi]) > mesh_clearance[vi]:
            p, ac, sr = contact_mesh(p, ac, sr, mesh, mesh_thickness, mesh_max_dist)
        return p, ac, sr

    return types.SimpleNamespace(
        capsule_store=capsule_store, capsule_view=capsule_view, box_store=box_store, box_view=box_view,
        int_store=int_store, int_view=int_view, float_store=float_store, float_view=float_view,
        plane_store=plane_store, plane_load=plane_load, mode_store=mode_store,
        float_slot_store=float_slot_store, float_slot_load=float_slot_load, mode_load=mode_load,
        tile_store=tile_store, tile_load=tile_load, pos_store=pos_store, pos_load=pos_load, pos_at=pos_at,
        slot_store4=slot_store4, slot_sum=slot_sum, vertex_contact=vertex_contact)
