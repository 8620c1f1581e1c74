"""``decafsim usd-check FILE...``: OpenUSD's validators, NVIDIA's asset validator and decafsim's checks; non-zero exit on any error.

Prints one line per issue (``FILE: severity: [check] where: message``) and a summary per
file. Exit status: 0 when no file has an error (warnings too with ``--strict``), 1 otherwise
(also for a missing, unreadable or corrupt file). See ``decafsim.usd.check`` for the checks.
NVIDIA's validator (``omniverse-asset-validator``, in the ``usd`` extra) runs when it is
installed; when it is not, one line on stderr says so and how to install it.
"""

import json
import sys

NAME = "usd-check"
HELP = ("validate USD files (OpenUSD validators, NVIDIA's asset validator when installed, topology, primvar lengths, "
        "extents, time codes); exit 1 on any error")


def add_arguments(parser):
    parser.add_argument("files", nargs="+", metavar="FILE", help=".usda, .usdc, .usd or .usdz files to check")
    parser.add_argument("--strict", action="store_true", help="treat warnings as errors")
    parser.add_argument("--no-validators", action="store_true",
                        help="skip pxr.UsdValidation and NVIDIA's asset validator; run only decafsim's checks")
    parser.add_argument("--json", action="store_true", help="print one JSON object {file: [issues]} instead of text")


def run(args) -> int:
    from decafsim.errors import UsdError
    from decafsim.usd.check import asset_validator_unavailable, check_stage

    quiet = getattr(args, "quiet", False)
    if not args.no_validators:
        missing = asset_validator_unavailable()
        if missing:
            print(f"usd-check: {missing}", file=sys.stderr)
    failing = {"error", "warning"} if args.strict else {"error"}
    report = {}
    status = 0
    for path in args.files:
        try:
            issues = [vars(i) for i in check_stage(path, validators=not args.no_validators)]
        except UsdError as exc:
            issues = [{"severity": "error", "check": "open", "where": str(path), "message": str(exc)}]
        report[path] = issues
        bad = [i for i in issues if i["severity"] in failing]
        if bad:
            status = 1
        if args.json:
            continue
        for i in issues:
            print(f"{path}: {i['severity']}: [{i['check']}] {i['where']}: {i['message']}", file=sys.stdout)
        if not quiet or bad:
            counts = {s: sum(i["severity"] == s for i in issues) for s in ("error", "warning", "info")}
            verdict = "FAIL" if bad else "ok"
            print(f"{path}: {verdict} ({counts['error']} errors, {counts['warning']} warnings, {counts['info']} infos)")
    if args.json:
        print(json.dumps(report, indent=2))
    return status
