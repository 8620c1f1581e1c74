"""A triangle mesh with per-vertex colours as binary glTF 2.0 (GLB), and the colours themselves.

viser's ``add_mesh_simple`` takes one colour per mesh; a head coloured per vertex (stiffness,
|displacement|, contact) goes to the browser as a GLB with a ``COLOR_0`` attribute instead
(three.js turns on vertex colours for it). Positions and normals are float32, colours
normalised uint8 RGBA in linear light (glTF's convention: the sRGB colour-map values are
linearised here, the browser converts back), indices uint16 below 65536 vertices else uint32.
"""

import json
import struct

import numpy as np

__all__ = ["mesh_glb", "colormap_rgb", "colorbar_image"]

_GLB_MAGIC, _JSON_CHUNK, _BIN_CHUNK = 0x46546C67, 0x4E4F534A, 0x004E4942
_FLOAT, _UBYTE, _USHORT, _UINT = 5126, 5121, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


def _pad4(data: bytes, fill: bytes = b"\x00") -> bytes:
    return data + fill * (-len(data) % 4)


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, float32 [n, 3] (the sums of decafsim.geometry.topology.vertex_normals
    by bincount, a few times faster than its np.add.at for a picture per frame)."""
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    idx = F.ravel()
    n = np.stack([np.bincount(idx, np.repeat(fn[:, k], 3), minlength=len(V)) for k in range(3)], axis=1)
    return (n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)).astype(np.float32)


def mesh_glb(vertices, faces, colors, *, roughness: float = 0.75, double_sided: bool = True) -> bytes:
    """GLB bytes of one mesh.

    Args:
        vertices: positions [m], float [n, 3].
        faces: triangles, int [f, 3], counter-clockwise seen from outside.
        colors: sRGB per vertex in [0, 1], float [n, 3] (or one colour [3]).
        roughness: PBR roughness of the (non-metallic) material.
    """
    V = np.ascontiguousarray(vertices, np.float32)
    F = np.asarray(faces)
    n = len(V)
    N = _normals(V, F)
    rgb = np.broadcast_to(np.asarray(colors, np.float64), (n, 3))
    rgba = np.empty((n, 4), np.uint8)
    rgba[:, :3] = np.round(np.clip(_srgb_to_linear(np.clip(rgb, 0.0, 1.0)), 0.0, 1.0) * 255.0)
    rgba[:, 3] = 255
    index_type = _USHORT if n < 65536 else _UINT
    I = np.ascontiguousarray(F, np.uint16 if index_type == _USHORT else np.uint32).ravel()
    parts = [V.tobytes(), N.tobytes(), rgba.tobytes(), I.tobytes()]
    views, offset, blob = [], 0, b""
    targets = [_ARRAY_BUFFER, _ARRAY_BUFFER, _ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER]
    for data, target in zip(parts, targets):
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(data), "target": target})
        padded = _pad4(data)
        blob += padded
        offset += len(padded)
    lo, hi = V.min(axis=0), V.max(axis=0)
    doc = {
        "asset": {"version": "2.0", "generator": "decafsim.view"},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1, "COLOR_0": 2}, "indices": 3,
                                    "material": 0, "mode": 4}]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorFactor": [1, 1, 1, 1], "metallicFactor": 0.0,
                                                "roughnessFactor": float(roughness)}, "doubleSided": bool(double_sided)}],
        "buffers": [{"byteLength": len(blob)}],
        "bufferViews": views,
        "accessors": [
            {"bufferView": 0, "componentType": _FLOAT, "count": n, "type": "VEC3",
             "min": lo.tolist(), "max": hi.tolist()},
            {"bufferView": 1, "componentType": _FLOAT, "count": n, "type": "VEC3"},
            {"bufferView": 2, "componentType": _UBYTE, "normalized": True, "count": n, "type": "VEC4"},
            {"bufferView": 3, "componentType": index_type, "count": int(I.size), "type": "SCALAR"},
        ],
    }
    text = _pad4(json.dumps(doc, separators=(",", ":")).encode(), b" ")
    total = 12 + 8 + len(text) + 8 + len(blob)
    return b"".join([struct.pack("<III", _GLB_MAGIC, 2, total), struct.pack("<II", len(text), _JSON_CHUNK), text,
                     struct.pack("<II", len(blob), _BIN_CHUNK), blob])


def colormap_rgb(values, *, vmin: float, vmax: float, cmap: str = "viridis") -> np.ndarray:
    """sRGB [n, 3] in [0, 1] of ``values`` [n] through matplotlib's ``cmap``, clipped to [vmin, vmax]."""
    from .._optional import require

    matplotlib = require("matplotlib")
    span = max(float(vmax) - float(vmin), 1e-12)
    t = np.clip((np.asarray(values, np.float64) - float(vmin)) / span, 0.0, 1.0)
    return matplotlib.colormaps[cmap](t)[:, :3]


def colorbar_image(*, vmin: float, vmax: float, label: str, cmap: str = "viridis", width: int = 256) -> np.ndarray:
    """A horizontal colour bar with its end values and label, uint8 RGB [56, width, 3] (matplotlib, Agg)."""
    from .._optional import require

    require("matplotlib")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width / 100.0, 0.56), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.08, 0.55, 0.84, 0.4))
    ax.imshow(np.linspace(0.0, 1.0, 256)[None, :], aspect="auto", cmap=cmap, extent=(vmin, vmax, 0, 1))
    ax.set_yticks([])
    ax.set_xticks([vmin, vmax])
    ax.tick_params(labelsize=7, length=2, pad=1)
    ax.set_xlabel(label, fontsize=7, labelpad=0)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[:, :, :3].copy()
