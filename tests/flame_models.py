"""Fake FLAME and MANO model files for tests: decimated copies of decafsim's head (~2,000 vertices, 300 identity +
100 expression random smooth bases, FLAME's pickle layout) and hand (~750 vertices, MANO's layout), other topologies
than decafsim's own. Decimation needs ``fast_simplification`` (callers ``pytest.importorskip`` it)."""

import numpy as np

from decafsim.assets import default_hand, default_head
from test_flame_stiffness import write_flame
from test_io_mano import _Ch, _dump as dump_chumpy

__all__ = ["decimate", "mano_arrays", "write_models", "dump_chumpy"]


def decimate(V, F, reduction):
    """(V float64 [n', 3], F int64 [m', 3]) of the mesh with ``reduction`` of its triangles removed."""
    import fast_simplification

    V2, F2 = fast_simplification.simplify(np.asarray(V, np.float32), np.asarray(F), target_reduction=reduction)
    return V2.astype(np.float64), F2.astype(np.int64)


def _nearest(V, W):
    return np.argmin(((V[:, None] - W[None]) ** 2).sum(2), axis=1)


def mano_arrays(V, F):
    """MANO's keys for a hand mesh V [n, 3] [m], F [m, 3]: weights and shape bases of the nearest embedded-hand vertex,
    a 6-vertex joint regressor, zero pose correctives (the tests read the rest hand's topology, not MANO's
    correctives)."""
    hand = default_hand()
    near = _nearest(V, hand.v_template.astype(np.float64))
    J = np.zeros((16, len(V)))
    for j in range(16):
        J[j, np.argsort(np.linalg.norm(V - hand.joints_rest[j], axis=1))[:6]] = 1 / 6
    kintree = np.stack([np.where(hand.parents < 0, 2**32 - 1, hand.parents), np.arange(16)]).astype(np.int64)
    return {"v_template": V, "f": F.astype(np.uint32), "weights": hand.weights[near].astype(np.float64),
            "kintree_table": kintree, "J_regressor": J, "shapedirs": _Ch(hand.shapedirs[near].astype(np.float64)),
            "posedirs": np.zeros((len(V), 3, 135)), "hands_components": np.eye(45), "hands_mean": np.zeros(45)}


def write_models(folder):
    """Write ``folder/generic_model.pkl`` (FLAME layout) and ``folder/MANO_RIGHT.pkl`` -> (flame path, mano path)."""
    head, hand = default_head(), default_hand()
    V, F = decimate(head.V, head.F, 0.6)
    flame = write_flame(folder / "generic_model.pkl", V, F, seed=3, components=(300, 100))
    Vk, Fk = decimate(hand.v_template, hand.faces, 0.5)
    mano = folder / "MANO_RIGHT.pkl"
    dump_chumpy(mano, mano_arrays(Vk, Fk))
    return flame, mano
