"""load_mano: round trip of a MANO-format pickle (NumPy arrays + a chumpy-like object), and its errors."""

import pickle
import sys
import types

import numpy as np
import pytest

from decafsim.assets.hand import default_hand
from decafsim.errors import AssetError, ShapeError
from decafsim.assets.hand_kinematics import HandKinematics
from decafsim.io.mano import load_mano


class _Ch:
    """Pickles like ``chumpy.ch.Ch``: NEWOBJ of the class, then BUILD with {"x": array, ...}."""

    def __init__(self, x):
        self.x = x
        self._dirty_vars = set()


def _dump(path, data):
    """Write ``data`` as a protocol-2 pickle whose _Ch objects name the class chumpy.ch.Ch."""
    chumpy, ch = types.ModuleType("chumpy"), types.ModuleType("chumpy.ch")
    chumpy.ch = ch
    ch.Ch = _Ch
    old = _Ch.__module__, _Ch.__qualname__
    _Ch.__module__, _Ch.__qualname__ = "chumpy.ch", "Ch"
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = chumpy, ch
    try:
        with open(path, "wb") as fh:
            pickle.dump(data, fh, protocol=2)
    finally:
        _Ch.__module__, _Ch.__qualname__ = old
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]


@pytest.fixture(scope="module")
def mano_arrays():
    """A small model in MANO's layout: the embedded hand's mesh, a vertex-average regressor, random bases."""
    hand = default_hand()
    rng = np.random.default_rng(0)
    V = hand.v_template.astype(np.float64)
    n = len(V)
    J_reg = np.zeros((16, n))
    for j in range(16):  # each joint: mean of its 6 nearest skin vertices
        near = np.argsort(np.linalg.norm(V - hand.joints_rest[j], axis=1))[:6]
        J_reg[j, near] = 1.0 / 6.0
    kintree = np.stack([np.where(hand.parents < 0, 2**32 - 1, hand.parents), np.arange(16)]).astype(np.int64)
    return {
        "v_template": V,
        "f": hand.faces.astype(np.uint32),
        "weights": hand.weights.astype(np.float64),
        "kintree_table": kintree,
        "J_regressor": J_reg,
        "shapedirs": _Ch(hand.shapedirs.astype(np.float64)),
        "posedirs": rng.normal(0, 1e-3, (n, 3, 135)),
        "hands_components": np.linalg.qr(rng.normal(size=(45, 45)))[0],
        "hands_mean": rng.normal(0, 0.1, 45),
        "bs_style": "lbs",
    }


def test_round_trip(tmp_path, mano_arrays, device):
    """Arrays written in MANO's pickle format come back in the HandModel; posing works on the device."""
    path = tmp_path / "MANO_RIGHT.pkl"
    _dump(path, mano_arrays)
    model = load_mano(path)
    src = mano_arrays
    assert model.side == "right" and model.source == str(path)
    np.testing.assert_allclose(model.v_template, src["v_template"], atol=1e-7)
    np.testing.assert_array_equal(model.faces, src["f"].astype(np.int32))
    np.testing.assert_allclose(model.shapedirs, src["shapedirs"].x, atol=1e-7)
    np.testing.assert_allclose(model.posedirs, src["posedirs"], atol=1e-7)
    np.testing.assert_allclose(model.J_regressor, src["J_regressor"], atol=1e-7)
    np.testing.assert_array_equal(model.parents, np.where(src["kintree_table"][0] > 15, -1, src["kintree_table"][0]))
    np.testing.assert_allclose(model.joints_rest, src["J_regressor"] @ src["v_template"], atol=1e-6)
    np.testing.assert_allclose(model.joint_shapedirs, np.einsum("jv,vck->jck", src["J_regressor"], src["shapedirs"].x),
                               atol=1e-6)
    coeffs = np.arange(6) * 0.1
    np.testing.assert_allclose(model.pose_from_pca(coeffs), coeffs @ src["hands_components"][:6], atol=1e-6)
    np.testing.assert_allclose(model.pose_from_pca(coeffs, flat_hand_mean=False),
                               coeffs @ src["hands_components"][:6] + src["hands_mean"], atol=1e-6)
    # capsules were fitted to the skin: rest vertices lie within a few mm of the capsule surface
    rest = model.forward()
    assert np.abs(rest.vertices - src["v_template"]).max() < 1e-6
    r = model.capsule_radius
    assert (r > 0.003).all() and (r < 0.03).all(), f"estimated radii {r.min():.4f}-{r.max():.4f} m"
    # posed with pose correctives: device kernels equal the NumPy model
    rng = np.random.default_rng(1)
    pose, shape = rng.normal(0, 0.3, 45), rng.normal(0, 1, 10)
    hk = HandKinematics(model, device=device)
    hk.set_parameters(pose, shape, [0.1, 0.2, 0.3], [0.0, 0.1, 0.0])
    hk.update()
    ref = model.forward64(pose, shape, [0.1, 0.2, 0.3], [0.0, 0.1, 0.0])
    err = np.abs(hk.numpy().vertices - ref[0]).max()
    assert err < 1e-5, f"MANO model: kernel vs numpy {err:.3g} m"
    left = load_mano(tmp_path / "MANO_RIGHT.pkl", side="left")
    assert left.side == "left"


def test_missing_key_is_an_asset_error(tmp_path, mano_arrays):
    """A file without posedirs names the key that is missing."""
    path = tmp_path / "MANO_RIGHT.pkl"
    _dump(path, {k: v for k, v in mano_arrays.items() if k != "posedirs"})
    with pytest.raises(AssetError, match="posedirs"):
        load_mano(path)


def test_wrong_shape_is_an_asset_error(tmp_path, mano_arrays):
    """Weights for 15 joints are refused with the key and the expected shape."""
    path = tmp_path / "MANO_RIGHT.pkl"
    _dump(path, {**mano_arrays, "weights": mano_arrays["weights"][:, :15]})
    with pytest.raises(AssetError, match=r"'weights' has shape \[1500, 15\], expected \[1500, 16\]"):
        load_mano(path)


def test_wrong_pose_length_is_a_shape_error(tmp_path, mano_arrays):
    """Posing a loaded MANO model with 48 values (global + hand) is refused."""
    path = tmp_path / "MANO_RIGHT.pkl"
    _dump(path, mano_arrays)
    with pytest.raises(ShapeError, match="expected 45"):
        load_mano(path).forward(np.zeros(48))


def test_missing_file_is_an_asset_error(tmp_path):
    """A path that does not exist says so."""
    with pytest.raises(AssetError, match="not found"):
        load_mano(tmp_path / "MANO_RIGHT.pkl")
