"""Reading benchmarks/results/*.json and formatting its numbers: the helpers every table of tables.py uses.

Standard library only (the GPU runner stamps with tables.py on a machine with nothing else).
"""

import glob
import json
import math
import os
import re


HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
REQUIRED = ("commit", "device_name", "command")
RUN_SUFFIX = re.compile(r"_(s\d+[a-z]?|run\d+|r\d+|final|rerun|again)(?=[_.])")
DEVICE_ORDER = {"CPU": 0, "H100": 1, "H200": 2}

# ---------------------------------------------------------------------------------------------------------------
# results files and their records

def load(results=RESULTS):
    """{file name: parsed JSON} of every ``*.json`` in ``results``, by name."""
    out = {}
    for path in sorted(glob.glob(os.path.join(results, "*.json"))):
        with open(path) as f:
            out[os.path.basename(path)] = json.load(f)
    return out


def records(doc):
    """The records of one results file: a list's dicts, a wrapper's ``records`` (each inheriting the wrapper's
    other keys, e.g. its commit and command), or the file's one dict."""
    if isinstance(doc, list):
        return [r for r in doc if isinstance(r, dict)]
    if isinstance(doc, dict) and isinstance(doc.get("records"), list):
        top = {k: v for k, v in doc.items() if k != "records"}
        return [{**top, **r} for r in doc["records"] if isinstance(r, dict)]
    return [doc] if isinstance(doc, dict) else []


def commit(r):
    """The decafsim commit a record measured, short."""
    c = r.get("commit") or r.get("decafsim_commit") or ""
    return str(c)[:7]


def device(r):
    """Short device name: H100, H200, CPU (a host name like x86_64 is a CPU)."""
    name = str(r.get("device_name") or r.get("device") or "")
    m = re.search(r"\b([A-Z]\d{3,4}[A-Z]?)\b", name)
    if m:
        return m.group(1)
    return "CPU" if name in ("CPU", "cpu", "x86_64", "aarch64", "") or "cpu" in name.lower() else name


def select(res, prefix, filt=None):
    """[(file name, record)] of the files named ``prefix*`` (and containing ``filt``), CPU first, then by GPU."""
    out = []
    for name, doc in res.items():
        if name.startswith(prefix) and (not filt or filt in name):
            out.extend((name, r) for r in records(doc))
    out.sort(key=lambda nr: (DEVICE_ORDER.get(device(nr[1]), 9), device(nr[1])))
    return out


def problems(res):
    """What a results directory breaks of its rules: records without commit / device name / command, file names
    with a numbered-run suffix (one current file per benchmark, device and configuration)."""
    out = []
    for name, doc in res.items():
        if RUN_SUFFIX.search(name):
            out.append(f"{name}: a run suffix in the name; name files by benchmark, device and configuration")
        for i, r in enumerate(records(doc)):
            have = {"commit": commit(r), "device_name": r.get("device_name"), "command": r.get("command")}
            missing = [k for k in REQUIRED if not have[k]]
            if missing:
                out.append(f"{name}: record {i} has no {', '.join(missing)} (python benchmarks/tables.py --stamp)")
    return out


# ---------------------------------------------------------------------------------------------------------------
# formatting

def num(x):
    """A finite float or None."""
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def ms(x):
    """Milliseconds with about three significant digits."""
    x = num(x)
    if x is None:
        return "-"
    return f"{x:.3f}" if x < 1 else f"{x:.2f}" if x < 10 else f"{x:.1f}" if x < 1000 else f"{x:,.0f}"


def count(x):
    x = num(x)
    return "-" if x is None else f"{x:,.0f}"


def ratio(x):
    x = num(x)
    return "-" if x is None else f"{x:.2f}x"


def sci(x):
    x = num(x)
    return "-" if x is None else "0" if x == 0 else f"{x:.1e}"


def table(header, rows):
    """A Markdown table; columns whose header starts with '>' are right-aligned (the '>' is dropped)."""
    names = [h.lstrip(">") for h in header]
    rule = ["---:" if h.startswith(">") else "---" for h in header]
    lines = ["| " + " | ".join(names) + " |", "| " + " | ".join(rule) + " |"]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in rows]
    return lines or ["(no results)"]


def nothing(what):
    return [f"(no {what} results in benchmarks/results)"]
