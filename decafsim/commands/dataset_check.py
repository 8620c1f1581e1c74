"""``decafsim dataset-check DIR [--repair]``: verify a dataset's manifest, checksums, digests and schema (or a
Decaf release folder's files, shapes and frame counts); exit 1 on any problem. ``--repair`` first rebuilds a lost or truncated manifest from the intact
episode folders (:func:`decafsim.data.dataset.repair_manifest`)."""

import sys

NAME = "dataset-check"
HELP = "verify a decafsim dataset folder (manifest, sha256 checksums, array digests and schema, frame counts)"


def add_arguments(parser):
    parser.add_argument("path", help="dataset folder (the one holding manifest.json), or a Decaf release folder or its "
                                     "train/ or test/ folder")
    parser.add_argument("--no-checksums", action="store_true", help="skip hashing the files and arrays (faster)")
    parser.add_argument("--json", action="store_true", help="print the problems as a JSON list")
    parser.add_argument("--repair", action="store_true",
                        help="first rebuild manifest.json from the episode folders whose arrays and episode.json match "
                             "their own digests (after a lost or truncated manifest; folders that fail are left out "
                             "and listed), then check")


def run(args) -> int:
    from ..data.dataset import check_dataset, open_dataset, read_manifest, repair_manifest
    from ..errors import DatasetError
    from ..io.decaf import is_decaf_release

    quiet = getattr(args, "quiet", False)
    decaf = is_decaf_release(args.path)
    if decaf and args.repair:
        print(f"decafsim {NAME}: error: {args.path} is a Decaf release folder; it has no manifest to repair", file=sys.stderr)
        return 1
    if args.repair:
        lines = repair_manifest(args.path)
        if not args.json and not quiet:
            for line in lines:
                print(line)
    if not args.json and not decaf:
        try:
            read_manifest(args.path)
        except DatasetError as exc:  # nothing else can be checked: one line, naming --repair where it helps
            print(f"decafsim {NAME}: error: {exc}", file=sys.stderr)
            return 1
    problems = check_dataset(args.path, checksums=not args.no_checksums)
    if args.json:
        import json

        print(json.dumps([p._asdict() for p in problems], indent=1))
    elif problems:
        for p in problems:
            print(f"{p.file}: {p.what}\n    fix: {p.fix}")
        print(f"{len(problems)} problem(s) in {args.path}")
    elif not quiet:
        ds = open_dataset(args.path)
        print(f"{args.path}: OK ({len(ds)} episodes, {ds.frame_count} frames)")
    return 1 if problems else 0
