"""Run every ``benchmarks/*.py`` script as a subprocess and write one Markdown report.

Each script runs with this interpreter from the repository root (``MPLBACKEND=Agg``), with a
per-script timeout; its exit status, wall time and full output (stdout, then stderr) go into
``--report`` (default ``results/benchmark_report.md``), after a summary table. Scripts keep
their own defaults (pass ``--only`` to select some, ``--list`` to see them). Timings in the
report depend on the machine's load: compare ratios inside one script's output, not absolute
numbers across runs.

Progress: the bar counts scripts; while one runs, its elapsed time and its latest output (a
line it printed, or the state of its own progress bar) refresh twice a second, and the lines it
prints are echoed as they come (``--quiet``: the bar only). A script's output is unbuffered
(``PYTHONUNBUFFERED=1``), so a long benchmark such as ``bench_evaluation.py`` (40 s to 2 min)
shows its table rows as they are measured.

Exit status: 0 when every script exited 0, 1 otherwise.

Example::

    sreach-benchmark                     # everything (the dissertation's tables)
    sreach-benchmark --only envs genz    # bench_envs.py and bench_genz.py
"""

from __future__ import annotations

import argparse
import codecs
import datetime as _dt
import glob
import os
import platform
import queue
import subprocess
import sys
import threading
import time
from typing import Callable, List, Optional

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def discover(bench_dir: str, only=None):
    """The benchmark scripts (sorted), optionally those whose name contains one of ``only``."""
    scripts = sorted(p for p in glob.glob(os.path.join(bench_dir, "*.py")) if not os.path.basename(p).startswith("_"))
    if only:
        scripts = [p for p in scripts if any(o in os.path.basename(p) for o in only)]
    return scripts


class _Pump(threading.Thread):
    """Read a child's pipe as it writes: keep the whole text, put every finished line on
    ``lines`` (when given) and remember the latest non-empty segment (a line, or a tqdm redraw
    ended by a carriage return)."""

    def __init__(self, pipe, lines: Optional["queue.Queue[str]"] = None):
        super().__init__(daemon=True)
        self.pipe = pipe
        self.lines = lines
        self.chunks: List[str] = []
        self.latest = ""
        self.latest_at = 0.0  # time.monotonic() of the latest segment
        self._partial = ""

    def run(self) -> None:
        decoder = codecs.getincrementaldecoder("utf-8")("replace")
        fd = self.pipe.fileno()
        while True:
            data = os.read(fd, 4096)
            if not data:
                break
            self._take(decoder.decode(data))
        self._take(decoder.decode(b"", final=True) + "\n")

    def _take(self, text: str) -> None:
        self.chunks.append(text)
        *done, self._partial = (self._partial + text).split("\n")
        for line in done:
            final = line.split("\r")[-1].rstrip()
            if final and self.lines is not None:
                self.lines.put(final)
        segments = [seg.strip() for seg in "\n".join(done + [self._partial]).replace("\r", "\n").split("\n")]
        latest = next((seg for seg in reversed(segments) if seg), "")
        if latest:
            self.latest, self.latest_at = latest, time.monotonic()

    @property
    def text(self) -> str:
        return "".join(self.chunks)[:-1] if self.chunks else ""


def run_one(path: str, timeout: float, on_line: Optional[Callable[[str], None]] = None,
            on_tick: Optional[Callable[[float, str], None]] = None):
    """Run one script; return a dict with status, seconds, stdout, stderr.

    ``on_line(line)`` gets each line the script prints (as it prints it); ``on_tick(elapsed,
    latest)`` is called about twice a second with the elapsed seconds and the latest output
    segment of either stream (a printed line, or a redraw of the script's progress bar). Both
    run in this thread."""
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONUNBUFFERED="1",
               PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, path], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    lines: "queue.Queue[str]" = queue.Queue()
    out, err = _Pump(proc.stdout, lines), _Pump(proc.stderr)
    out.start()
    err.start()
    status = None
    while proc.poll() is None:
        if time.perf_counter() - t0 > timeout:
            proc.kill()
            status = "timeout"
            break
        try:
            line = lines.get(timeout=0.5)
            if on_line is not None:
                on_line(line)
        except queue.Empty:
            pass
        if on_tick is not None:  # the latest output, from either stream
            on_tick(time.perf_counter() - t0, max((out, err), key=lambda pump: pump.latest_at).latest)
    proc.wait()
    out.join()
    err.join()
    while not lines.empty():
        line = lines.get()
        if on_line is not None:
            on_line(line)
    stderr = err.text + (f"\n[killed after {timeout:g} s]" if status == "timeout" else "")
    return {"script": os.path.relpath(path, ROOT), "status": proc.returncode if status is None else status,
            "seconds": time.perf_counter() - t0, "stdout": out.text, "stderr": stderr}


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
    ap.add_argument("--quiet", action="store_true", help="do not echo the scripts' output (the bar still moves)")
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
        name = os.path.basename(p)
        bar.set_postfix_str(name)

        def tick(elapsed: float, latest: str, name: str = name) -> None:
            bar.set_postfix_str(f"{name} {elapsed:.0f} s | {latest[:70]}", refresh=True)

        def echo(line: str, name: str = name) -> None:
            tqdm.write(f"  {name}: {line}")

        r = run_one(p, args.timeout, on_line=None if args.quiet else echo, on_tick=tick)
        results.append(r)
        tqdm.write(f"{r['script']}: {'ok' if r['status'] == 0 else r['status']} ({r['seconds']:.1f} s)")
    write_report(results, args.report)
    print(f"wrote {args.report}")
    return 0 if all(r["status"] == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
