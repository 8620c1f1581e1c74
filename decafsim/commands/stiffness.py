"""``decafsim stiffness``: skull-skin distance stiffness map of a head (paper Sec. 4.2, Eq. 15-16).

Examples::

    decafsim stiffness --out map.npz --png map.png            # the default head
    decafsim stiffness --head skin.obj --skull skull.obj --exponent 4 --max-distance 0.025 --out map.npz
    decafsim stiffness --head-model generic_model.pkl --out flame_map.npz  # the default head's map on FLAME
    decafsim stiffness --head-model generic_model.pkl --skull skull.obj --out flame_map.npz

``--head-model`` maps a FLAME model's topology (one value per FLAME vertex): Eq. 15-16 of its
template against ``--skull`` when given, else the default head's map carried onto the template
(similarity alignment, then the value at the closest point of the aligned default surface;
:func:`decafsim.stiffness.transfer_default_stiffness`). ``decafsim generate --head-model`` uses the same map.

The ``.npz`` holds ``stiffness`` [vertex_count], ``edge_stiffness`` [edge_count],
``bend_stiffness`` [bend_count], ``distance`` [m] [vertex_count], ``edges`` [edge_count, 2],
``bends`` [bend_count, 4], ``exponent`` and ``max_distance`` [m]; read it with
``decafsim.stiffness.StiffnessMap.load``.
"""

import math

NAME = "stiffness"
HELP = "compute the skull-skin distance (SSD) stiffness map of a head (paper Eq. 15-16) and save it as .npz"


def add_arguments(parser):
    """Add the options of ``decafsim stiffness`` to an ``argparse`` parser (``--quiet`` comes from the cli)."""
    parser.add_argument("--head", metavar="H", help="skin mesh file in metres (OBJ/PLY/STL/...); default: the built-in head")
    parser.add_argument("--skull", metavar="S", help="skull mesh file in metres; required with --head, optional with --head-model")
    parser.add_argument("--head-model", metavar="FLAME.pkl",
                        help="FLAME model file (generic_model.pkl / .npz): the map on its topology; without --skull the "
                             "default head's map is carried onto the FLAME template")
    parser.add_argument("--exponent", metavar="B", type=float, default=4.0, help="b of Eq. 15, s = (1 - d_hat)^b (default 4)")
    parser.add_argument(
        "--max-distance",
        metavar="M",
        type=float,
        default=None,
        help="clamp [m] on the skin-skull distance before Eq. 16 (default 0.025); vertices farther from "
        "the skull (neck) get s = 0; 'inf' for the paper's unclamped normalisation",
    )
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="Warp device (default cpu)")
    parser.add_argument("--out", metavar="MAP.npz", required=True, help="the stiffness map to write (.npz)")
    parser.add_argument("--png", metavar="MAP.png", help="also write a picture of the head coloured by stiffness")


def _load_inputs(args):
    """(V, F, skull_V, skull_F, regions or None, source description) from the options."""
    from ..errors import AssetError

    if getattr(args, "head_model", None) is not None:
        if args.head is not None:
            raise AssetError("give --head (a skin mesh) or --head-model (a FLAME model file), not both")
        return None
    if (args.head is None) != (args.skull is None):
        raise AssetError("give both --head and --skull (skin and skull meshes in metres), or neither for the default head")
    if args.head is None:
        from ..assets import default_head

        head = default_head()
        return head.V, head.F, head.skull_V, head.skull_F, getattr(head, "regions", None), "default head"
    try:
        from ..io import load_head
    except ModuleNotFoundError as exc:  # decafsim.io.head not there yet: two plain meshes
        if exc.name != "decafsim.io.head":
            raise
        load_head = None
    source = f"{args.head} + {args.skull}"
    if load_head is not None:
        head = load_head(args.head, args.skull)
        return head.V, head.F, head.skull_V, head.skull_F, getattr(head, "regions", None), source
    from ..io import load_mesh

    V, F = load_mesh(args.head)
    SV, SF = load_mesh(args.skull)
    return V, F, SV, SF, None, source


def _device(name):
    import warp as wp

    from ..errors import DecafsimError

    wp.init()
    if name == "cuda" and not wp.is_cuda_available():
        raise DecafsimError("--device cuda: no CUDA device is available to Warp here; use --device cpu")
    return wp.get_device("cuda:0" if name == "cuda" else "cpu")


def run(args) -> int:
    """Compute, save and (with ``--png``) draw the map; returns 0. Raises DecafsimError subclasses."""
    import numpy as np

    from ..errors import StiffnessError
    from ..stiffness import DEFAULT_MAX_DISTANCE, ssd_stiffness

    quiet = getattr(args, "quiet", False)
    if not str(args.out).endswith(".npz"):
        raise StiffnessError(f"--out must name a .npz file, got '{args.out}'")
    max_distance = DEFAULT_MAX_DISTANCE if args.max_distance is None else float(args.max_distance)
    device = _device(args.device)
    inputs = _load_inputs(args)
    if inputs is None:  # --head-model: the FLAME topology
        from ..io import flame_stiffness, load_flame

        model = load_flame(args.head_model, shape_count=0, expression_count=0)
        V, F, regions = model.v_template, model.faces, None
        source = f"{args.head_model} + {args.skull}" if args.skull else f"{args.head_model} (default head's map carried over)"
        smap = flame_stiffness(args.head_model, args.skull, exponent=args.exponent, max_distance=max_distance, device=device)
    else:
        V, F, SV, SF, regions, source = inputs
        smap = ssd_stiffness(V, F, SV, SF, exponent=args.exponent, max_distance=max_distance, device=device)
    smap.save(args.out)
    if args.png:
        from ..plotting import render_head_scalar

        label = f"SSD stiffness s = (1 - d_hat)^{args.exponent:g}"
        render_head_scalar(V, F, smap.stiffness, args.png, title=f"{source}: {len(V)} vertices", label=label, vmin=0.0, vmax=1.0)
    if not quiet:
        d_mm = smap.distance * 1000.0
        clamp = "none" if math.isinf(max_distance) else f"{max_distance * 1000.0:g} mm"
        clamped = int(np.count_nonzero(smap.distance >= max_distance))
        print(f"head      {source}: {len(V)} vertices, {len(smap.edges)} edges, {len(smap.bends)} bends")
        print(f"distance  {d_mm.min():.2f} .. {d_mm.max():.2f} mm (median {np.median(d_mm):.2f}); clamp {clamp}, {clamped} vertices at it")
        print(f"stiffness mean {smap.stiffness.mean():.3f}, median {np.median(smap.stiffness):.3f} (b = {args.exponent:g})")
        for name, idx in (regions or {}).items():
            idx = np.asarray(idx)
            idx = np.flatnonzero(idx) if idx.dtype == bool else idx
            if idx.size:
                print(f"  {name:12s} mean s {smap.stiffness[idx].mean():.3f}  mean d {d_mm[idx].mean():6.2f} mm")
        print(f"wrote     {args.out}" + (f", {args.png}" if args.png else ""))
    return 0
