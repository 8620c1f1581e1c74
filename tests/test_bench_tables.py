"""benchmarks/tables.py: the result tables in the docs match benchmarks/results, and the generator works.

No GPU, no benchmark run: the repository check reads the JSON records, the rest uses tiny synthetic ones.
"""

import importlib.util
import json
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _tables():
    spec = importlib.util.spec_from_file_location("bench_tables", os.path.join(ROOT, "benchmarks", "tables.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _solver_record(**kw):
    r = {
        "case": "head_x1",
        "variant": "full",
        "scenes": 1,
        "device": "cpu",
        "device_name": "CPU",
        "method": "gauss_seidel",
        "ms_per_frame": 40.0,
        "scene_frames_per_s": 25.0,
        "newton_ms_per_frame": 140.0,
        "ratio": 3.5,
        "stretch_residual_p99_end": 3.7e-4,
        "contact_vertices": 6,
        "decafsim_commit": "abcdef0123",
        "command": "python benchmarks/bench_solver.py --device cpu --scenes 1 --json x.json",
    }
    r.update(kw)
    return r


def _write(path, doc):
    path.write_text(json.dumps(doc, indent=1))


def test_repository_tables_match_the_results(capsys):
    """`tables.py --check` on the repository: every marked table equals what the results files give, and
    every record names its commit, device and command (run `python benchmarks/tables.py` after new results)."""
    rc = _tables().main(["--check"])
    assert rc == 0, f"tables.py --check failed:\n{capsys.readouterr().out}"


def test_generator_fills_checks_and_names_a_drifted_region(tmp_path, capsys):
    """A synthetic results folder and a Markdown file with two regions: the generator writes the rows,
    --check passes on the written file, and a hand edit makes --check exit 1 naming that region."""
    t = _tables()
    results = tmp_path / "results"
    results.mkdir()
    _write(
        results / "bench_solver_cpu.json",
        [
            _solver_record(),
            _solver_record(case="head_stretch_bend_x1", variant="stretch_bend", ms_per_frame=38.0, ratio=3.68),
        ],
    )
    _write(
        results / "bench_solver_h100_x1024.json",
        [
            _solver_record(
                case="head_block256r80s3_x1024",
                scenes=1024,
                device="cuda:0",
                device_name="NVIDIA H100 80GB HBM3",
                ms_per_frame=66.4,
                scene_frames_per_s=15415.0,
                newton_ms_per_frame=269.8,
                ratio=4.06,
                contact_vertices=6144,
            )
        ],
    )
    doc = tmp_path / "README.md"
    doc.write_text(
        "# numbers\n\n<!-- tables:begin bench_solver -->\nold\n<!-- tables:end bench_solver -->\n\ntext\n\n"
        "<!-- tables:begin bench_solver:h100 -->\n<!-- tables:end bench_solver:h100 -->\n"
    )
    args = ["--results", str(results), str(doc)]
    assert t.main(args) == 0
    text = doc.read_text()
    all_rows = text.split("<!-- tables:begin bench_solver -->")[1].split("<!-- tables:end bench_solver -->")[0]
    assert all_rows.count("\n| CPU |") == 2 and all_rows.count("\n| H100 |") == 1, all_rows
    assert "| 40.0 |" in all_rows and "| 3.50x |" in all_rows and "| 3.7e-04 |" in all_rows, all_rows
    assert "`BLOCK`: 256 threads, <= 80 registers, positions in shared memory" in all_rows, all_rows
    h100 = text.split("<!-- tables:begin bench_solver:h100 -->")[1]
    assert "| H100 | 1,024 |" in h100 and "| CPU |" not in h100, h100
    assert text.startswith("# numbers\n") and "\ntext\n" in text, "text outside the markers must stay"

    capsys.readouterr()
    assert t.main(["--check", *args]) == 0, capsys.readouterr().out
    doc.write_text(text.replace("| 66.4 |", "| 60.0 |"))
    assert t.main(["--check", *args]) == 1
    out = capsys.readouterr().out
    assert "region bench_solver " in out and "region bench_solver:h100 " in out, out


def test_check_names_records_without_metadata_and_run_suffixes(tmp_path, capsys):
    """--check fails on a record without a command and on a numbered-run file name, naming both files."""
    t = _tables()
    results = tmp_path / "results"
    results.mkdir()
    bare = _solver_record()
    del bare["command"]
    _write(results / "bench_solver_cpu.json", [bare])
    _write(results / "bench_solver_cpu_final.json", [_solver_record()])
    doc = tmp_path / "README.md"
    doc.write_text("<!-- tables:begin bench_solver -->\n<!-- tables:end bench_solver -->\n")
    t.main(["--results", str(results), str(doc)])
    capsys.readouterr()
    assert t.main(["--check", "--results", str(results), str(doc)]) == 1
    out = capsys.readouterr().out
    assert "bench_solver_cpu.json: record 0 has no command" in out, out
    assert "bench_solver_cpu_final.json: a run suffix" in out, out


def test_unknown_region_and_missing_end_are_errors(tmp_path):
    """A region name the generator does not know, or a begin marker without its end, stops with the file named."""
    t = _tables()
    doc = tmp_path / "a.md"
    doc.write_text("<!-- tables:begin no_such_table -->\n<!-- tables:end no_such_table -->\n")
    with pytest.raises(SystemExit, match="unknown table region 'no_such_table'"):
        t.main(["--results", str(tmp_path), str(doc)])
    doc.write_text("<!-- tables:begin bench_grad -->\n")
    with pytest.raises(SystemExit, match="without its"):
        t.main(["--results", str(tmp_path), str(doc)])


def test_stamp_adds_what_is_missing_and_appends_into_a_file(tmp_path):
    """--stamp fills command, commit and device name where a record lacks them and keeps what it has;
    --into appends a second pass's records to the first file and removes the second."""
    t = _tables()
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    rec = _solver_record()
    for key in ("command", "decafsim_commit", "device_name"):
        del rec[key]
    _write(first, [rec, _solver_record()])
    _write(second, [_solver_record(ms_per_frame=39.0)])
    assert (
        t.main(["--stamp", str(first), "--command", "bench A", "--commit", "1234567", "--device-name", "NVIDIA H200"])
        == 0
    )
    a = json.loads(first.read_text())
    assert (a[0]["command"], a[0]["commit"], a[0]["device_name"]) == ("bench A", "1234567", "NVIDIA H200"), a[0]
    assert a[1]["command"].startswith("python benchmarks/bench_solver.py") and "commit" not in a[1], a[1]
    assert t.main(["--stamp", str(second), "--command", "bench B", "--into", str(first)]) == 0
    a = json.loads(first.read_text())
    assert [r["ms_per_frame"] for r in a] == [40.0, 40.0, 39.0] and not second.exists(), a

    wrapped = tmp_path / "gen.json"  # bench_generate's layout: the wrapper gets the fields, its records inherit them
    _write(
        wrapped,
        {
            "benchmark": "bench_generate",
            "records": [{"case": "generate", "device": "cpu", "workers": 2, "frames_per_s": 17.1}],
        },
    )
    t.main(["--stamp", str(wrapped), "--command", "bench C", "--commit", "7654321"])
    recs = t.records(json.loads(wrapped.read_text()))
    assert (recs[0]["command"], recs[0]["commit"], recs[0]["device_name"]) == ("bench C", "7654321", "CPU"), recs
    assert t.problems({"bench_generate_cpu.json": json.loads(wrapped.read_text())}) == []


def test_fastest_paths_prefer_records_beside_newton_and_skip_the_warm_start():
    """solver_paths: per device, scene count and variant, the fastest record timed beside Newton wins over a faster
    one without Newton's time; a warm-started record (another setting) is never the fastest path; the bench_solver
    table names it warm-started."""
    t = _tables()
    fast_alone = _solver_record(case="head_block256s3_x64", scenes=64, ms_per_frame=10.0, newton_ms_per_frame=None,
                                ratio=None)
    beside = _solver_record(case="head_block256s3_x64", scenes=64, ms_per_frame=12.0)
    warm = _solver_record(case="head_block256s3_warm_x64", scenes=64, ms_per_frame=5.0, warm_start=True,
                          newton_ms_per_frame=None, ratio=None)
    res = {"bench_solver_a.json": [fast_alone, warm], "bench_solver_b.json": [beside]}
    rows = [line for line in t.solver_paths(res) if line.startswith("| CPU")]
    assert len(rows) == 1 and "| 12.0 |" in rows[0] and "| 140.0 |" in rows[0], rows
    alone = [line for line in t.solver_paths({"bench_solver_a.json": [fast_alone, warm]}) if line.startswith("| CPU")]
    assert len(alone) == 1 and "| 10.0 |" in alone[0], alone  # no record beside Newton: the fastest, never the warm
    assert t.solver_path(warm).endswith(", warm-started") and "warm" not in t.solver_path(beside)
