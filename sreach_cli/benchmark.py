"""Run every ``benchmarks/*.py`` script as a subprocess and write one Markdown report.

Each script runs with this interpreter from the repository root (``MPLBACKEND=Agg``), with a
per-script timeout; its exit status, wall time and full output (stdout, then stderr) go into
``--report`` (default ``results/benchmark_report.md``), after a summary table. Scripts keep
their own defaults (pass ``--only`` to select some, ``--list`` to see them). Timings in the
report depend on the machine's load: compare ratios inside one script's output, not absolute
numbers across runs.

Exit status: 0 when every script exited 0, 1 otherwise.

Example::

    sreach-benchmark                     # everything (the dissertation's tables)
    sreach-benchmark --only envs genz    # bench_envs.py and bench_genz.py
"""

from __future__ import annotations

import argparse
import datetime as _dt
import glob
import os
import platform
import subprocess
import sys
import time

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def discover(bench_dir: str, only=None):
    """The benchmark scripts (sorted), optionally those whose name contains one of ``only``."""
    scripts = sorted(p for p in glob.glob(os.path.join(bench_dir, "*.py")) if not os.path.basename(p).startswith("_"))
    if only:
        scripts = [p for p in scripts if any(o in os.path.basename(p) for o in only)]
    return scripts


def run_one(path: str, timeout: float):
    """Run one script; return a dict with status, seconds, stdout, stderr."""
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, path], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
        status, out, err = proc.returncode, proc.stdout, proc.stderr
    except subprocess.TimeoutExpired as exc:
        status = "timeout"
        out = exc.stdout.decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        err = (exc.stderr.decode() if isinstance(exc.stderr, bytes) else (exc.stderr or "")) + f"\n[killed after {timeout:g} s]"
    return {"script": os.path.relpath(path, ROOT), "status": status, "seconds": time.perf_counter() - t0,
            "stdout": out, "stderr": err}


def _strip_bars(text: str) -> str:
    """Drop tqdm carriage-return redraws (keep each line's final state)."""
    return "\n".join(line.split("\r")[-1] for line in text.splitlines())


def write_report(results, path: str) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    lines = [
        "# Benchmark report",
        "",
        f"Generated {_dt.datetime.now(_dt.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')} by `scripts/benchmark.py` "
        f"on {platform.platform()}, Python {platform.python_version()}, {os.cpu_count()} CPU(s).",
        "",
        "| script | status | seconds |",
        "|---|---|---|",
    ]
    for r in results:
        status = "ok" if r["status"] == 0 else f"**{r['status']}**"
        lines.append(f"| `{r['script']}` | {status} | {r['seconds']:.1f} |")
    for r in results:
        lines += ["", f"## `{r['script']}`", "", f"exit status: {r['status']}, {r['seconds']:.1f} s", "", "```text",
                  _strip_bars(r["stdout"]).rstrip() or "(no output)", "```"]
        err = _strip_bars(r["stderr"]).strip()
        if err:
            lines += ["", "<details><summary>stderr</summary>", "", "```text", err, "```", "", "</details>"]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="sreach-benchmark", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bench-dir", default=os.path.join(ROOT, "benchmarks"))
    ap.add_argument("--only", nargs="*", default=None, help="run only scripts whose file name contains one of these")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per script (default 3600)")
    ap.add_argument("--report", default=os.path.join("results", "benchmark_report.md"))
    ap.add_argument("--list", action="store_true", help="list the scripts and exit")
    args = ap.parse_args(argv)

    scripts = discover(args.bench_dir, args.only)
    if args.list or not scripts:
        for p in scripts:
            print(os.path.relpath(p, ROOT))
        if not scripts:
            print(f"no benchmark scripts found in {args.bench_dir}")
        return 0 if args.list else 1
    from tqdm import tqdm

    results = []
    bar = tqdm(scripts, desc="benchmarks", unit="script")
    for p in bar:
        bar.set_postfix_str(os.path.basename(p))
        r = run_one(p, args.timeout)
        results.append(r)
        tqdm.write(f"{r['script']}: {'ok' if r['status'] == 0 else r['status']} ({r['seconds']:.1f} s)")
    write_report(results, args.report)
    print(f"wrote {args.report}")
    return 0 if all(r["status"] == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
