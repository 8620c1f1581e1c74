"""``decafsim tetra``: tetrahedralise the tissue between skin and skull (optional volumetric head).

Writes ``FILE`` (.npz: nodes, tets, skull_nodes, skin_tet, skin_weights, quality) and beside it
a ``.vtu`` that ParaView, pyvista and meshio read, and prints a quality summary (tet count,
minimum dihedral angle, inverted tets, embedding error of the skin).
"""

import json
from pathlib import Path

NAME = "tetra"
HELP = "tetrahedralise the soft tissue between the skin and the skull (fTetWild); writes npz + vtu"


def add_arguments(parser):
    parser.add_argument("--head", default=None, help="skin mesh (any format trimesh reads; default: embedded head)")
    parser.add_argument("--skull", default=None, help="skull mesh (needed with --head)")
    parser.add_argument("--edge-length", type=float, default=0.006, help="target tet edge length [m] (default 0.006)")
    parser.add_argument("--out", required=True, help="output .npz (a .vtu is written beside it)")


def write_vtu(tissue, path: Path) -> None:
    """The tet mesh as a VTK unstructured grid with skull_nodes as point data."""
    import numpy as np

    from decafsim._optional import require

    pv = require("pyvista")
    cells = np.hstack([np.full((len(tissue.tets), 1), 4), tissue.tets]).astype(np.int64).ravel()
    celltypes = np.full(len(tissue.tets), 10, np.uint8)  # VTK_TETRA
    grid = pv.UnstructuredGrid(cells, celltypes, tissue.nodes.astype(np.float64))
    grid.point_data["skull_nodes"] = tissue.skull_nodes.astype(np.uint8)
    grid.save(str(path))


def run(args) -> int:
    from decafsim.errors import SceneError
    from decafsim.geometry.tetra import tetrahedralize_tissue

    if (args.head is None) != (args.skull is None):
        raise SceneError("decafsim tetra: give both --head and --skull, or neither (the embedded head)")
    if args.head is None:
        from decafsim.assets import default_head

        head = default_head()
        skin_V, skin_F, skull_V, skull_F = head.V, head.F, head.skull_V, head.skull_F
    else:
        from decafsim.io import load_mesh

        skin_V, skin_F = load_mesh(args.head)
        skull_V, skull_F = load_mesh(args.skull)
    if not args.quiet:
        print(f"tetrahedralising {len(skin_V)} skin + {len(skull_V)} skull vertices (edge {args.edge_length * 1e3:.1f} mm)...")
    tissue = tetrahedralize_tissue(skin_V, skin_F, skull_V, skull_F, edge_length=args.edge_length)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tissue.save(out)
    vtu = out.with_suffix(".vtu")
    write_vtu(tissue, vtu)
    if not args.quiet:
        print(json.dumps(tissue.quality, indent=2))
        print(f"wrote {out} and {vtu}")
    return 0
