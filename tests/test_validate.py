"""decafsim.geometry.validate: every documented error, with the index and name in its message; closed-form distances."""

import numpy as np
import pytest

from decafsim.errors import DecafsimError, MeshError, ShapeError, StiffnessError
from decafsim.geometry.validate import validate_array, validate_mesh, validate_skull_inside, validate_stiffness


def _sphere(radius, level=2):
    """Closed sphere (subdivided octahedron), outward winding: V float64 [n, 3], F int64 [m, 3]."""
    V = [np.array(p, float) for p in [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]]
    F = [(0, 2, 4), (2, 1, 4), (1, 3, 4), (3, 0, 4), (2, 0, 5), (1, 2, 5), (3, 1, 5), (0, 3, 5)]
    for _ in range(level):
        mid = {}

        def m(a, b):
            key = (min(a, b), max(a, b))
            if key not in mid:
                mid[key] = len(V)
                V.append((V[a] + V[b]) / 2)
            return mid[key]

        F = [t for a, b, c in F for t in ((a, m(a, b), m(c, a)), (b, m(b, c), m(a, b)), (c, m(c, a), m(b, c)),
                                         (m(a, b), m(b, c), m(c, a)))]
    V = np.array([v / np.linalg.norm(v) for v in V]) * radius
    return V, np.array(F, np.int64)


def test_validate_array_shape_dtype_finite():
    """Shape, dtype kind and NaN checks name the array and the first bad index; the error class is chosen."""
    a = np.zeros((4, 3), np.float32)
    assert validate_array(a, name="pts", shape=(None, 3), dtype_kind="f") is a
    with pytest.raises(ShapeError, match=r"pts: shape \[4, 2\] does not match the expected shape \[any, 3\]"):
        validate_array(np.zeros((4, 2)), name="pts", shape=(None, 3), dtype_kind="f")
    with pytest.raises(ShapeError, match=r"pts: shape \[12\]"):
        validate_array(np.zeros(12), name="pts", shape=(None, 3), dtype_kind="f")
    with pytest.raises(ShapeError, match="idx: dtype float64 is not signed integer or unsigned integer"):
        validate_array(np.zeros((2, 3)), name="idx", shape=(None, 3), dtype_kind="iu")
    b = np.zeros((4, 3))
    b[2, 1] = np.inf
    with pytest.raises(StiffnessError, match=r"pts: 1 non-finite value\(s\).*index \(2, 1\)"):
        validate_array(b, name="pts", shape=(None, 3), dtype_kind="f", finite=True, error=StiffnessError)


def test_validate_mesh_accepts_and_converts():
    """A closed sphere passes and comes back as C-contiguous float32 / int32."""
    V, F = _sphere(0.1)
    V32, F32 = validate_mesh(V, F.astype(np.uint64), name="sphere", require_closed=True)
    assert V32.dtype == np.float32 and F32.dtype == np.int32 and V32.flags.c_contiguous and F32.flags.c_contiguous
    np.testing.assert_array_equal(F32, F)


def test_validate_mesh_errors_name_the_element():
    """Each mesh defect raises MeshError / ShapeError naming the mesh and the vertex, face or edge."""
    V, F = _sphere(0.1, level=1)
    with pytest.raises(MeshError, match=r"skin.obj: the mesh is empty \(0 vertices, 0 faces\)"):
        validate_mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32), name="skin.obj")
    with pytest.raises(MeshError, match="the mesh is empty"):
        validate_mesh(V, np.zeros((0, 3), np.int32), name="skin.obj")
    with pytest.raises(ShapeError, match=r"skin.obj: vertices V: shape \[18, 2\]"):
        validate_mesh(V[:, :2], F, name="skin.obj")
    with pytest.raises(ShapeError, match=r"skin.obj: faces F: dtype float64"):
        validate_mesh(V, F.astype(np.float64), name="skin.obj")
    Vn = V.copy()
    Vn[[4, 9]] = np.nan
    with pytest.raises(MeshError, match=r"skin.obj: 2 vertex position\(s\) are NaN or inf \(vertex index 4, 9\)"):
        validate_mesh(Vn, F, name="skin.obj")
    with pytest.raises(MeshError, match=r"vertex index 3 overflow float32"):
        Vb = V.copy()
        Vb[3, 0] = 1e39
        validate_mesh(Vb, F, name="skin.obj")
    Fo = F.copy()
    Fo[6, 1] = len(V)
    with pytest.raises(MeshError, match=rf"face index 6; face 6 = \[{Fo[6, 0]}, {len(V)}, {Fo[6, 2]}\], valid indices 0..{len(V) - 1}"):
        validate_mesh(V, Fo, name="skin.obj")
    Fo[6, 1] = -1
    with pytest.raises(MeshError, match="face index 6"):
        validate_mesh(V, Fo, name="skin.obj")
    Fd = F.copy()
    Fd[3, 2] = Fd[3, 0]
    with pytest.raises(MeshError, match=r"1 degenerate face\(s\) \(face index 3; .*repeats a vertex"):
        validate_mesh(V, Fd, name="skin.obj")
    flat = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], float)
    with pytest.raises(MeshError, match=r"face index 0; face 0 = \[0, 1, 2\] has area 0 m\^2"):
        validate_mesh(flat, np.array([[0, 1, 2], [0, 1, 3]]), name="flat", require_closed=False)


def test_validate_mesh_topology_errors():
    """Non-manifold edges, open boundaries and flipped faces name the edge and the faces."""
    V, F = _sphere(0.1, level=1)
    with pytest.raises(MeshError, match=r"skin.obj: the surface is not closed: 3 boundary edge\(s\), first edge .* of face"):
        validate_mesh(V, F[1:], name="skin.obj", require_closed=True)
    V2, F2 = validate_mesh(V, F[1:], name="skin.obj", require_closed=False)
    assert len(F2) == len(F) - 1
    Ff = F.copy()
    Ff[5] = Ff[5, ::-1]
    with pytest.raises(MeshError, match=r"inconsistent winding: 3 edge\(s\).*in faces .*5"):
        validate_mesh(V, Ff, name="skin.obj")
    # a fin: a third triangle on an edge of the sphere
    a, b = int(F[0, 0]), int(F[0, 1])
    Vfin = np.vstack([V, [[0.3, 0.3, 0.3]]])
    Ffin = np.vstack([F, [[a, b, len(V)]]])
    with pytest.raises(MeshError, match=rf"1 non-manifold edge\(s\).*edge \({min(a, b)}, {max(a, b)}\) is used by faces"):
        validate_mesh(Vfin, Ffin, name="skin.obj")


def test_skull_inside_distances_match_concentric_spheres():
    """Skull sphere r = 80 mm inside skin sphere R = 100 mm: depth between the inscribed and the true gap."""
    skin_V, skin_F = _sphere(0.100, level=3)
    skull_V, skull_F = _sphere(0.080, level=2)
    depth = validate_skull_inside(skin_V, skin_F, skull_V, skull_F, name="head")
    tri = skin_V[skin_F]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inscribed = np.min(np.abs(np.einsum("ij,ij->i", normals / np.linalg.norm(normals, axis=1, keepdims=True), tri[:, 0])))
    lo, hi = inscribed - 0.080 - 1e-9, 0.100 - 0.080 + 1e-9
    assert depth.shape == (len(skull_V),)
    assert lo <= depth.min() and depth.max() <= hi, f"depth [{depth.min():.6f}, {depth.max():.6f}] m not in [{lo:.6f}, {hi:.6f}]"
    with pytest.raises(MeshError, match=r"clearance 25 mm"):
        validate_skull_inside(skin_V, skin_F, skull_V, skull_F, name="head", clearance=0.025)


def test_skull_outside_names_the_worst_vertex():
    """A skull vertex pushed 20 mm through the skin is named, with its signed depth in millimetres."""
    skin_V, skin_F = _sphere(0.100, level=3)
    skull_V, skull_F = _sphere(0.080, level=2)
    skull_V = skull_V.copy()
    skull_V[17] *= 0.120 / 0.080  # 120 mm from the centre: 20 mm outside
    skull_V[30] *= 0.105 / 0.080  # 5 mm outside, not the worst
    with pytest.raises(MeshError) as exc:
        validate_skull_inside(skin_V, skin_F, skull_V, skull_F, name="my_head.obj")
    msg = str(exc.value)
    assert "my_head.obj: 2 skull vertex/vertices are not strictly inside" in msg and "skull vertex 17" in msg, msg
    depth_mm = float(msg.split("signed depth ")[1].split(" mm")[0])
    assert -20.5 < depth_mm < -19.5, f"depth {depth_mm} mm, expected about -20 mm (outside)"


def test_skull_inside_bad_input():
    """Wrong shapes and empty surfaces are reported before any distance is computed."""
    skin_V, skin_F = _sphere(0.1, level=1)
    with pytest.raises(ShapeError, match="head: skull vertices: shape"):
        validate_skull_inside(skin_V, skin_F, skin_V[:, :2], skin_F, name="head")
    with pytest.raises(MeshError, match="head: the skin or the skull is empty"):
        validate_skull_inside(skin_V, skin_F, np.zeros((0, 3)), np.zeros((0, 3), np.int32), name="head")
    bad = skin_V.copy() * 0.5
    bad[2] = np.nan
    with pytest.raises(MeshError, match=r"head: 1 skull vertex position\(s\) are NaN or inf \(skull vertex index 2\)"):
        validate_skull_inside(skin_V, skin_F, bad, skin_F, name="head")
    Fo = skin_F.copy()
    Fo[4, 0] = 99
    with pytest.raises(MeshError, match=r"head: skin face 4 = \[99, "):
        validate_skull_inside(skin_V, Fo, bad[:1] * 0, skin_F, name="head")


def test_validate_stiffness():
    """Length, NaN, range and dtype of a stiffness map: StiffnessError naming the vertex and the value."""
    s = np.linspace(0.0, 1.0, 10)
    out = validate_stiffness(s, 10, name="stiff.npz")
    assert out.dtype == np.float32 and out.shape == (10,)
    with pytest.raises(StiffnessError, match=r"stiff.npz: shape \[9\] does not match the expected shape \[10\]"):
        validate_stiffness(s[:9], 10, name="stiff.npz")
    bad = s.copy()
    bad[4] = np.nan
    with pytest.raises(StiffnessError, match=r"stiff.npz: 1 non-finite value\(s\).*index \(4,\)"):
        validate_stiffness(bad, 10, name="stiff.npz")
    bad[4] = 1.5
    with pytest.raises(StiffnessError, match=r"stiff.npz: 1 value\(s\) outside \[0, 1\] \(vertex index 4; vertex 4 = 1.5"):
        validate_stiffness(bad, 10, name="stiff.npz")
    with pytest.raises(StiffnessError, match="dtype <U1"):
        validate_stiffness(np.array(["a"] * 10), 10)
    assert issubclass(StiffnessError, DecafsimError) and issubclass(MeshError, ValueError)
