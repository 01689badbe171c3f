"""Reliability table (issue 19, item 8): the command-line tools tried as a careless or hostile
user would, each class of bad input, option or signal classified from what happened.

Every class runs the real CLI as a subprocess (``python -m parasim_jax.<cli> ...``, with a
timeout) on files made here, in a temporary folder, from the bundled data (``data/``), with the
smallest settings the CLI allows, and is judged automatically from its exit status, its stderr
and the files it left:

* **clear** -- a non-zero exit (2 for bad input) whose message (the error line, and the
  warnings just before it; not argparse's usage text) names what is wrong (the option, the
  file, and where relevant the column and the row: the words listed per class), before any
  work: the fresh ``--output`` folder was not created and the error came within ``CLEAR_S``
  seconds (the time to import a CLI, ``--help``, measured first, + 10 s: less than any fit);
* **handled** -- it ran and either its answer is right (measured against the same CLI on the
  clean data, or against the synthetic truth) or a warning on stderr names the problem (the
  words listed per class; also when the run then stopped with an error instead of an answer);
  after a signal: exit 130, a ``summary.json`` with ``status: interrupted`` holding every stage
  that had finished;
* **lost** -- work was done and nothing (or less than had finished) was saved, a traceback, a
  timeout, or a refusal only after the long work;
* **silent** -- it ran (exit 0) with no warning naming the problem, and the answer is wrong
  or its statistics NaN/inf;
* **unclear** -- a refusal whose message does not name what the class needs (a problem too;
  the issue counted such cases among its 41).

Each class's row records its rule in words. Usage: ``python benchmarks/reliability.py
[--only REGEX] [--keep DIR]`` -> ``results/reliability.{json,md}`` (not with ``--only``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS_DIR, machine_info, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "data" / "synthetic_g12.csv"
LOG = REPO / "data" / "logs" / "prometheus_2022_telemetrum.csv"
UNWRITABLE = Path("/proc/parasim-no-such/run")  # /proc refuses new files, even for root
CLEAR_S = 15.0  # a refusal later than this counts as after the work: set to the import time + 10 s in main()
TB = "Traceback (most recent call last)"
ENV = dict(os.environ, MPLBACKEND="Agg", PYTHONUNBUFFERED="1")
OUTCOMES = ("clear", "handled", "lost", "silent", "unclear")


# --- running a CLI ------------------------------------------------------------------------------


@dataclasses.dataclass
class Run:
    argv: list
    rc: int | None
    out: str
    err: str
    wall: float
    timed_out: bool = False
    progress_at_signal: int | None = None
    signal_s: float | None = None  # seconds from the start to the first signal


def _cmd(cli: str, args) -> list[str]:
    return [sys.executable, "-m", f"parasim_jax.{cli}", *map(str, args)]


def invoke(cli: str, args, timeout: float = 180.0, cwd: Path | None = None) -> Run:
    argv = _cmd(cli, args)
    t0 = time.perf_counter()
    try:
        p = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, env=ENV, cwd=cwd or REPO,
                           errors="replace")
        return Run(argv, p.returncode, p.stdout, p.stderr, time.perf_counter() - t0)
    except subprocess.TimeoutExpired as e:
        dec = (lambda b: b.decode(errors="replace") if isinstance(b, bytes) else (b or ""))
        return Run(argv, None, dec(e.stdout), dec(e.stderr), time.perf_counter() - t0, timed_out=True)


def invoke_with_signals(cli: str, args, pattern: str, signals, *, min_progress: int = 0, timeout: float = 300.0,
                        wait_after: float = 0.0) -> Run:
    """Start the CLI, wait until ``pattern`` (a regex whose group 1, if any, is a progress
    count >= ``min_progress``) shows on its stderr, then send ``signals`` (``[(signal,
    delay before it [s]), ...]``) to its process group, as a terminal's Ctrl-C does."""
    argv = _cmd(cli, args)
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV, cwd=REPO,
                            start_new_session=True)
    err, out = bytearray(), bytearray()

    def pump(stream, buf):
        while chunk := stream.read1(4096):
            buf.extend(chunk)

    threads = [threading.Thread(target=pump, args=(proc.stderr, err), daemon=True),
               threading.Thread(target=pump, args=(proc.stdout, out), daemon=True)]
    for th in threads:
        th.start()
    rx = re.compile(pattern.encode())
    seen = None
    try:
        while True:
            if proc.poll() is not None or time.perf_counter() - t0 > timeout:
                break
            ms = [m for m in rx.finditer(bytes(err))]
            if ms:
                last = ms[-1]
                count = int(last.group(1)) if rx.groups else 0
                if count >= min_progress:
                    seen = count
                    break
            time.sleep(0.05)
        sig_t = None
        if seen is not None and proc.poll() is None:
            time.sleep(wait_after)
            sig_t = time.perf_counter() - t0
            for sig, delay in signals:
                time.sleep(delay)
                if proc.poll() is None:
                    os.killpg(proc.pid, sig)
        rc = proc.wait(timeout=max(1.0, timeout - (time.perf_counter() - t0)))
        timed_out = False
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        rc, timed_out, sig_t = proc.wait(), True, None
    for th in threads:
        th.join(timeout=5)
    r = Run(argv, rc, out.decode(errors="replace"), err.decode(errors="replace"), time.perf_counter() - t0,
            timed_out=timed_out or seen is None, progress_at_signal=seen, signal_s=sig_t)
    if seen is None and not timed_out:
        r.err += f"\n[benchmark: the pattern {pattern!r} never showed; the run ended with {rc}]"
    return r


def error_line(err: str) -> str:
    """The line a user reads first: the ``error:`` line, else a warning, else the last line."""
    lines = [s.strip() for s in err.replace("\r", "\n").splitlines() if s.strip()]
    for key in (": error: ", "WARNING", "data check of", "interrupted", "Error"):
        for i, s in enumerate(lines):
            if key in s:
                if key == "data check of" and i + 1 < len(lines):  # its first finding says what
                    return f"{s} {lines[i + 1]}"
                return s
    return lines[-1] if lines else ""


def _without_usage(err: str) -> str:
    """stderr without argparse's usage block (which names every option)."""
    out, skip = [], False
    for ln in err.splitlines():
        if ln.startswith("usage: "):
            skip = True
        if skip and ": error: " in ln:
            skip = False
        if not skip:
            out.append(ln)
    return "\n".join(out)


def _json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def _finite(*xs) -> bool:
    return all(isinstance(x, (int, float)) and math.isfinite(x) for x in xs)


# --- the judges ---------------------------------------------------------------------------------


def judge_input(r: Run, *, names=(), warn=(), answer: Callable[[Run], tuple[bool, str]] | None = None,
                fresh_out: Path | None = None) -> tuple[str, str]:
    """A bad input or option: clear if refused naming ``names`` before any work; handled if
    it ran and the answer is right or stderr names the problem (every word of ``warn``);
    silent if it ran, no such warning, and the answer is wrong."""
    if r.timed_out:
        return "lost", f"no result within the timeout ({r.wall:.0f} s)"
    if TB in r.err:
        return "lost", f"a traceback (exit {r.rc}): {r.err.strip().splitlines()[-1][:200]}"
    if r.rc != 0:
        warned = bool(warn) and all(w in r.err for w in warn)
        late = ("the output folder was created" if fresh_out is not None and fresh_out.exists() else
                f"after {r.wall:.0f} s (> {CLEAR_S:g} s)" if r.wall > CLEAR_S else None)
        if late and warned:  # the check named it before the work; the work then failed instead of answering
            return "handled", f"a warning named it ({list(warn)}); the run then stopped with exit {r.rc} ({late})"
        block = _without_usage(r.err)  # the error line and any warning before it, not argparse's usage text
        miss = [w for w in names if w not in block]
        if miss:
            return "unclear", f"exit {r.rc}, but the message does not name {miss}"
        if late:
            return "lost", f"refused (exit {r.rc}) only after the work ({late})"
        return "clear", f"exit {r.rc} in {r.wall:.1f} s, naming {list(names)}"
    warned = bool(warn) and all(w in r.err for w in warn)
    ok, why = answer(r) if answer is not None else (None, "no answer to check")
    if warned:
        return "handled", f"ran; a warning names it ({list(warn)}); answer: {why}"
    if ok:
        return "handled", f"ran; the answer is right ({why})"
    return "silent", f"ran with no warning naming it ({list(warn)}); answer: {why}"


def judge_stopped(r: Run, out: Path, *, summary: str = "summary.json",
                  keeps: Callable[[dict], tuple[bool, str]] | None = None) -> tuple[str, str]:
    """A signal: handled if exit 130, ``summary`` says interrupted, no traceback and no
    half-written file, and ``keeps`` (what had finished before the signal) is in it."""
    if r.progress_at_signal is None:
        return "lost", "the run ended or hung before the signal could be sent: " + error_line(r.err)[:200]
    if r.timed_out:
        return "lost", f"did not stop within the timeout ({r.wall:.0f} s)"
    if TB in r.err:
        return "lost", f"a traceback (exit {r.rc}): {r.err.strip().splitlines()[-1][:200]}"
    s = _json(out / summary)
    if s is None:
        return "lost", f"exit {r.rc}, no readable {summary}"
    tmp = [p.name for p in out.rglob("*.tmp")]
    if tmp:
        return "lost", f"half-written files left: {tmp}"
    if r.rc != 130 or s.get("status") != "interrupted":
        return "lost", f"exit {r.rc}, status {s.get('status')!r} (expected 130 and interrupted)"
    ok, why = keeps(s) if keeps is not None else (True, "")
    if not ok:
        return "lost", f"exit 130, status interrupted, but {why}"
    return "handled", f"exit 130, {summary} status interrupted; {why}"


# --- the files ------------------------------------------------------------------------------


def read_rows(path: Path) -> tuple[list[str], list[list[str]]]:
    lines = path.read_text().splitlines()
    return lines[0].split(","), [ln.split(",") for ln in lines[1:]]


def write_dataset(folder: Path, name: str, header, rows, sidecar: dict | None = None, *, raw: bytes | None = None,
                  sidecar_raw: bytes | None = None) -> Path:
    """``folder/name.csv`` (from ``header``/``rows``, or the bytes ``raw``) and its sidecar."""
    csv_path = folder / f"{name}.csv"
    if raw is not None:
        csv_path.write_bytes(raw)
    else:
        csv_path.write_text("\n".join(",".join(r) for r in [header, *rows]) + "\n")
    side = folder / f"{name}.json"
    if sidecar_raw is not None:
        side.write_bytes(sidecar_raw)
    else:
        side.write_text(json.dumps(sidecar if sidecar is not None else BASE_SIDECAR, indent=1))
    return csv_path


BASE_SIDECAR = json.loads(DATA.with_suffix(".json").read_text())


def make_datasets(folder: Path) -> dict[str, Path]:
    """The bad datasets, made from ``data/synthetic_g12.csv`` (121 rows at 1 Hz)."""
    header, rows = read_rows(DATA)
    col = {c: i for i, c in enumerate(header)}
    n = len(rows)

    def changed(f=None, **cols):
        new = [list(r) for r in rows]
        for c, fn in cols.items():
            for k, r in enumerate(new):
                r[col[c]] = repr(fn(float(r[col[c]]), k))
        return f(new) if f else new

    def cell(r, c, text):
        def f(new):
            new[r - 1][col[c]] = text
            return new
        return f

    out = {}

    def put(name, hdr=header, rws=None, **kw):
        out[name] = write_dataset(folder, name, hdr, rws if rws is not None else rows, **kw)

    put("clean")
    put("bom", raw=b"\xef\xbb\xbf" + DATA.read_bytes())
    put("cell_1e308", rws=changed(cell(51, "Z", "1e308")))
    put("cell_inf", rws=changed(cell(51, "Z", "inf")))
    put("cell_nan", rws=changed(cell(31, "Xdot", "nan")))
    put("cell_text", rws=changed(cell(31, "Xdot", "abc")))
    put("cell_empty_t", rws=changed(cell(31, "t", "")))
    put("spike_500m", rws=changed(Z=lambda z, k: z + (500.0 if k == 56 else 0.0)))
    put("glitch_row1", rws=changed(Z=lambda z, k: z + (60.0 if k == 0 else 0.0)))
    put("feet", rws=changed(X=lambda x, k: x / 0.3048, Y=lambda x, k: x / 0.3048, Z=lambda x, k: x / 0.3048))
    put("time_ms", rws=changed(t=lambda t, k: t * 1000.0))
    put("z_up", rws=changed(Z=lambda z, k: -z))
    put("zdot_up", rws=changed(Zdot=lambda v, k: -v))
    put("wind_from", rws=changed(wind_x=lambda w, k: -w, wind_y=lambda w, k: -w))
    zdot0 = rows[0][col["Zdot"]]
    put("dead_zdot", rws=changed(Zdot=lambda v, k: float(zdot0)))
    put("below_datum", rws=changed(Z=lambda z, k: z + 1300.0))
    put("rows_2", rws=rows[:2])
    put("rows_9", rws=rows[:9])
    swapped = [list(r) for r in rows]
    swapped[40], swapped[41] = swapped[41], swapped[40]
    put("unsorted", rws=swapped)
    put("duplicate_time", rws=rows[:41] + [rows[40]] + rows[41:])
    drop = col["Ydot"]
    put("missing_column", hdr=[h for i, h in enumerate(header) if i != drop],
        rws=[[v for i, v in enumerate(r) if i != drop] for r in rows])
    put("extra_column", hdr=header + ["p"], rws=[r + ["0.0"] for r in rows])
    put("ragged_row", rws=changed(lambda new: new[:60] + [new[60] + ["1.0"]] + new[61:]))
    text = DATA.read_text()
    put("utf16", raw=text.encode("utf-16"))
    put("latin1", raw=text.replace(rows[30][col["Xdot"]], rows[30][col["Xdot"]] + "\u00b0", 1).encode("latin-1"))
    put("empty_file", raw=b"")
    put("binary", raw=np.random.default_rng(19).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    put("truncated", raw=text[: len(text) // 2 + 7].encode())  # cut in the middle of a row
    ft = json.loads(json.dumps(BASE_SIDECAR))
    ft["units"]["Z"] = "ft"
    put("sidecar_ft", sidecar=ft)
    put("sidecar_deep", sidecar_raw=b"[" * 200_000 + b"]" * 200_000)
    put("sidecar_utf16", sidecar_raw=json.dumps(BASE_SIDECAR).encode("utf-16"))
    put("sidecar_missing")
    (folder / "sidecar_missing.json").unlink()
    assert n == 121
    return out


def make_logs(folder: Path) -> dict[str, Path]:
    """Bad logger files, made from the bundled TeleMetrum export."""
    raw = LOG.read_bytes()
    lines = raw.split(b"\n")
    out = {}

    def put(name, data: bytes):
        p = folder / f"log_{name}.csv"
        p.write_bytes(data)
        out[name] = p

    put("bom", b"\xef\xbb\xbf" + raw)
    put("utf16", raw.decode().encode("utf-16"))
    put("empty", b"")
    put("binary", np.random.default_rng(7).integers(0, 256, 8192, dtype=np.uint8).tobytes())
    put("header_only", lines[0] + b"\n")
    put("first_200_rows", b"\n".join(lines[:201]) + b"\n")  # the pad and the boost: no descent
    bad = list(lines)
    fields = bad[3000].split(b",")
    fields[8] = b"lots"  # the pressure
    bad[3000] = b",".join(fields)
    put("text_cell", b"\n".join(bad))
    put("not_altos", b"a,b,c\n1,2,3\n4,5,6\n")
    bad = list(lines)
    fields = bad[3000].split(b",")
    fields[8] = b"1e308"
    bad[3000] = b",".join(fields)
    put("cell_1e308", b"\n".join(bad))
    return out


def make_json_files(folder: Path) -> dict[str, Path]:
    out = {}

    def put(name, data: bytes | str):
        p = folder / name
        p.write_bytes(data if isinstance(data, bytes) else data.encode())
        out[name] = p

    put("g12.json", json.dumps({"preset": "G12"}))
    put("deep.json", b"[" * 200_000 + b"]" * 200_000)
    put("utf16.json", json.dumps({"preset": "G12"}).encode("utf-16"))
    # a huge JSON (64 MB): a valid system with a huge unknown entry
    put("huge.json", '{"preset": "G12", "comment": [' + ",".join(["1.5"] * 16_000_000) + "]}")
    put("estimate_text.json", json.dumps({"cd_scale": "x"}))
    put("estimate_unknown.json", json.dumps({"nonsense": 1.0}))
    put("mapping_deep.json", b"{\"a\":" * 100_000 + b"1" + b"}" * 100_000)
    put("effects.txt", "not python\n")
    put("effects_syntax.py", "from parasim_jax import AbstractEffect\nclass Gust(AbstractEffect:\n    pass\n")
    put("effects_raises.py", "raise RuntimeError('boom')\n")
    put("effects_none.py", "x = 1\n")
    wind = (REPO / "data" / "default_wind.csv").read_text()
    wl = wind.splitlines()
    put("wind_utf16.csv", wind.encode("utf-16"))
    put("wind_binary.csv", np.random.default_rng(3).integers(0, 256, 2048, dtype=np.uint8).tobytes())
    put("wind_unsorted.csv", "\n".join([wl[0], wl[1], wl[3], wl[2], *wl[4:]]) + "\n")
    put("wind_text.csv", "\n".join([wl[0], wl[1], ",".join(["x"] + wl[2].split(",")[1:]), *wl[3:]]) + "\n")
    return out


# --- the answers --------------------------------------------------------------------------------


def descent_answer(base: dict):
    """Right if C_d,eff within 1 % and Z0 within 3 m of the clean run's, the cost within 1.5 x
    the noise floor and no parameter on a bound that was not on it in the clean run."""

    def check(r: Run) -> tuple[bool, str]:
        out = Path(r.argv[r.argv.index("--output") + 1])
        s = _json(out / "descent.json")
        if s is None:
            return False, "no descent.json"
        cd = (s.get("effective_cd") or {}).get("value")
        p = (s.get("estimates") or {}).get("parameters") or {}
        z0 = (p.get("Z0") or {}).get("value")
        ratio = s.get("cost_ratio")
        if not _finite(cd, z0, ratio):
            return False, f"non-finite: C_d,eff {cd}, Z0 {z0}, cost ratio {ratio}"
        bound = sorted(k for k, v in p.items() if v.get("at_bound") and k not in base["at_bound"])
        words = (f"C_d,eff {cd:.4f} (clean {base['cd']:.4f}), Z0 {z0:.1f} m (clean {base['z0']:.1f}), cost "
                 f"{ratio:.3g} x floor" + (f", on a bound: {bound}" if bound else ""))
        ok = abs(cd / base["cd"] - 1) < 0.01 and abs(z0 - base["z0"]) < 3.0 and ratio < 1.5 and not bound
        return ok, words

    return check


def descent_baseline(s: dict) -> dict:
    p = s["estimates"]["parameters"]
    return {"cd": s["effective_cd"]["value"], "z0": p["Z0"]["value"], "ratio": s["cost_ratio"],
            "at_bound": sorted(k for k, v in p.items() if v.get("at_bound"))}


def study_answer(base: dict, truth: dict):
    """Right if the effective C_d is within 1 % of the clean run's, Z0 within 3 m of the truth
    and the final cost within 1.5 x the realised noise floor (all finite)."""

    def check(r: Run) -> tuple[bool, str]:
        out = Path(r.argv[r.argv.index("--output") + 1])
        s = _json(out / "summary.json")
        if s is None:
            return False, "no summary.json"
        cd = (((s.get("effective_cd") or {}).get("estimate")) or {}).get("median")
        z0 = (s.get("median_theta") or {}).get("Z0")
        real = ((s.get("noise_floor") or {}).get("realised") or {}).get("final_cost_ratio", {}).get("median")
        if not _finite(cd, z0, real):
            return False, f"non-finite: C_d,eff {cd}, Z0 {z0}, cost / realised floor {real}"
        words = (f"C_d,eff {cd:.4f} (clean {base['cd']:.4f}), Z0 {z0:.1f} m (truth {truth['Z0']:.1f}), cost "
                 f"{real:.3g} x the realised floor")
        return abs(cd / base["cd"] - 1) < 0.01 and abs(z0 - truth["Z0"]) < 3.0 and real < 1.5, words

    return check


# --- the classes ------------------------------------------------------------------------------


@dataclasses.dataclass
class Case:
    group: str
    name: str
    run: Callable[[], tuple[Run, str, str]]  # -> (run, outcome, rule result)
    rule: str


def build_cases(tmp: Path, only: str | None) -> list[Case]:
    ds_dir, log_dir, js_dir, out_root = (tmp / d for d in ("data", "logs", "json", "out"))
    for d in (ds_dir, log_dir, js_dir, out_root):
        d.mkdir()
    ds, logs, js = make_datasets(ds_dir), make_logs(log_dir), make_json_files(js_dir)
    import parasim_jax as ps

    short = ps.write_flight_data(ps.read_flight_data(DATA).subset(t_max=20.0), ds_dir / "first20s.csv")[0]
    afile = tmp / "afile"
    afile.write_text("x")
    counter = iter(range(10_000))

    def fresh(tag: str) -> Path:
        return out_root / f"{next(counter):03d}-{tag}"

    cases: list[Case] = []

    def add(group, name, rule, fn):
        if only is None or re.search(only, f"{group}/{name}"):
            cases.append(Case(group, name, fn, rule))

    # tiny settings of every CLI
    tiny = {
        "run": ["--data", short, "--starts", "1", "--iterations", "1", "--polish", "0", "--quiet"],
        "compare": ["--data", short, "--methods", "lm", "--starts", "1", "--lm-iterations", "1", "--quiet"],
        "diagnose": ["--data", short, "--starts", "1", "--iterations", "2", "--max-effects", "0", "--candidates",
                     "wind_bias", "--quiet"],
        "descent": ["--data", DATA, "--system", js["g12.json"], "--starts", "1", "--iterations", "10", "--quiet"],
        "simulate_cli": ["--duration", "5"],
        "ingest": [LOG],
    }

    def refused(cli, args, names, *, warn=(), answer=None, timeout=180.0, out=None, use_out=True):
        def fn():
            o = out if out is not None else fresh(cli)
            r = invoke(cli, [*args, *(["--output", o] if use_out else [])], timeout=timeout)
            return (r, *judge_input(r, names=[str(x) for x in names], warn=warn, answer=answer, fresh_out=o))
        return fn

    # --- 1. the output path ---------------------------------------------------------------------
    bad_out = {"a file": (afile, "exists and is not a folder"), "unwritable folder": (UNWRITABLE, "not writable"),
               "parent is a file": (afile / "run", "is a file")}
    for cli, base in tiny.items():
        for what, (path, words) in bad_out.items():
            add("output", f"{cli}: --output {what}", f"clear if exit 2 naming --output, {path.name} and "
                f"'{words}' within {CLEAR_S:g} s",
                lambda cli=cli, base=base, path=path, words=words: (lambda r: (r, *judge_input(
                    r, names=["--output", str(path), words])))(invoke(cli, [*base, "--output", path])))

    def reused(cli, first, second, files_check):
        def fn():
            o = fresh(f"reused-{cli}")
            r1 = invoke(cli, [*first, "--output", o], timeout=240)
            if r1.rc != 0:
                return r1, "lost", f"the first run failed (exit {r1.rc}): {error_line(r1.err)[:150]}"
            time.sleep(1.1)  # file times have a resolution; the second run's files are all newer
            t2 = time.time()
            r = invoke(cli, [*second, "--output", o], timeout=240)
            if r.rc != 0 or TB in r.err:
                return r, "lost", f"the second run failed (exit {r.rc}): {error_line(r.err)[:150]}"
            old = sorted(str(p.relative_to(o)) for p in o.rglob("*") if p.is_file() and p.stat().st_mtime < t2 - 0.5)
            ok, why = files_check(o)
            if old or not ok:
                return r, "silent", f"the folder mixes two runs: files of the first run left {old}; {why}"
            return r, "handled", f"every file is the second run's; {why}"
        return fn

    def study_files(o):
        s = _json(o / "summary.json") or {}
        n = len(s.get("starts") or [])
        rows = len((o / "starts.csv").read_text().splitlines()) - 1 if (o / "starts.csv").is_file() else None
        return n == 2 and rows == 2, f"summary has {n} starts and starts.csv {rows} rows (second run: 2; first: 3)"

    add("output", "run: reused --output folder", "handled if, after a 3-start run then a 2-start run into the same "
        "folder, every file is newer than the second run's start and summary/starts.csv hold 2 starts; else silent",
        reused("run", [*tiny["run"][:3], "3", *tiny["run"][4:]], [*tiny["run"][:3], "2", *tiny["run"][4:]],
               study_files))

    def sim_files(o):
        s = _json(o / "summary.json") or {}
        d = (s.get("inputs") or {}).get("duration_s")
        rows = len((o / "trajectory.csv").read_text().splitlines()) - 1 if (o / "trajectory.csv").is_file() else None
        return d == 3.0 and rows == 31, f"summary duration {d} s, trajectory.csv {rows} rows (second run: 3 s, 31)"

    add("output", "simulate_cli: reused --output folder", "as for run: a 5 s then a 3 s simulation into one folder",
        reused("simulate_cli", ["--duration", "5"], ["--duration", "3"], sim_files))

    # --- 2. signals --------------------------------------------------------------------------
    spsa_bar = r"SPSA x2:[^\r\n]*\| *(\d+)/400"
    study = ["--data", short, "--starts", "2", "--iterations", "400", "--chunk-size", "1", "--polish", "0"]

    def study_keeps(r):
        def keeps(s):
            n = s.get("completed_iterations")
            costs = [st.get("final_cost") for st in s.get("starts") or []]
            ok = isinstance(n, int) and n >= (r.progress_at_signal or 0) and len(costs) == 2 and _finite(*costs)
            return ok, (f"keeps {n} iterations (the bar showed {r.progress_at_signal} when signalled) and "
                        f"{len(costs)} finite final costs")
        return keeps

    for name, sigs in (("SIGINT once", [(signal.SIGINT, 0)]),
                       ("SIGINT twice", [(signal.SIGINT, 0), (signal.SIGINT, 0.05)]),
                       ("SIGTERM", [(signal.SIGTERM, 0)]),
                       ("SIGTERM then SIGINT", [(signal.SIGTERM, 0), (signal.SIGINT, 0.05)])):
        def fn(sigs=sigs):
            o = fresh("sig-run")
            r = invoke_with_signals("run", [*study, "--output", o], spsa_bar, sigs, min_progress=3)
            return (r, *judge_stopped(r, o, keeps=study_keeps(r)))
        add("signal", f"run: {name} mid-SPSA", "handled if exit 130, summary.json status interrupted, at least the "
            "iterations the progress bar showed kept with finite costs, no .tmp left; else lost", fn)

    def kill_resume():
        few = ["--data", short, "--starts", "2", "--iterations", "30", "--chunk-size", "1", "--polish", "0"]
        o, ref = fresh("kill-run"), fresh("ref-run")
        r = invoke_with_signals("run", [*few, "--output", o], r"SPSA x2:[^\r\n]*\| *(\d+)/30", [(signal.SIGKILL, 0)],
                                min_progress=3)
        if r.progress_at_signal is None:
            return r, "lost", "ended before the kill: " + error_line(r.err)[:150]
        if not (o / "checkpoint.npz").is_file():
            return r, "lost", "killed after some chunks, no checkpoint.npz"
        rr = invoke("run", ["--resume", o, "--quiet"], timeout=300)
        if rr.rc != 0 or TB in rr.err:
            return rr, "lost", f"--resume failed (exit {rr.rc}): {error_line(rr.err)[:150]}"
        rf = invoke("run", [*few, "--quiet", "--output", ref], timeout=300)
        a, b = _json(o / "summary.json"), _json(ref / "summary.json")
        same = a is not None and b is not None and [st["final_theta"] for st in a["starts"]] == \
            [st["final_theta"] for st in b["starts"]] and [st["final_cost"] for st in a["starts"]] == \
            [st["final_cost"] for st in b["starts"]]
        rr.signal_s, rr.progress_at_signal = r.signal_s, r.progress_at_signal
        if not same or rf.rc != 0:
            return rr, "lost", "resumed, but the estimates differ from an uninterrupted run's"
        return rr, "handled", (f"SIGKILL after {r.progress_at_signal} of 30 iterations, --resume completed; final "
                               "estimates and costs identical (==) to an uninterrupted run's")
    add("signal", "run: SIGKILL mid-SPSA, then --resume", "handled if checkpoint.npz survives the kill and "
        "--resume ends with exit 0 and final estimates and costs equal (bit for bit) to an uninterrupted run's; "
        "else lost", kill_resume)

    diag = ["--data", short, "--starts", "1", "--iterations", "3", "--max-effects", "0", "--candidates",
            "wind_bias,glide"]

    def diag_keeps(stage):
        def keeps(s):
            kept = ((s.get("extra") or {}).get("finished") or {}).get("nominal_theta")
            if stage == "nominal fit":
                return True, "stopped during the nominal fit: no stage had finished"
            done = bool(s.get("verdict")) and bool(s.get("candidates"))  # the diagnosis had finished
            has = done or (isinstance(kept, dict) and len(kept) == 19 and _finite(*kept.values()))
            return has, ("the nominal fit (finished before the signal) is kept: "
                         + (f"the whole diagnosis (it had finished; {s.get('status_reason')})" if done
                            else "its 19 base parameters")
                         if has else "the nominal fit, finished before the signal, is not in it (results: None)")
        return keeps

    for name, stage, sigs in (("SIGINT during the nominal fit", "nominal fit", [(signal.SIGINT, 0)]),
                              ("SIGTERM after the nominal fit", "nominal polish", [(signal.SIGTERM, 0)]),
                              ("SIGINT twice after the nominal fit", "nominal polish",
                               [(signal.SIGINT, 0), (signal.SIGINT, 0.05)])):
        def fn(stage=stage, sigs=sigs):
            o = fresh("sig-diag")
            r = invoke_with_signals("diagnose", [*diag, "--output", o], re.escape(stage) + r"[^\r\n]*\|", sigs,
                                    wait_after=1.0 if stage == "nominal fit" else 0.2)
            return (r, *judge_stopped(r, o, summary="diagnosis.json", keeps=diag_keeps(stage)))
        add("signal", f"diagnose: {name}", "handled if exit 130, diagnosis.json status interrupted and every "
            "stage finished before the signal kept; else lost", fn)

    comp = ["--data", short, "--methods", "lm,spsa-paper", "--starts", "1", "--lm-iterations", "5",
            "--spsa-iterations", "2000", "--chunk-size", "5"]

    def comp_keeps(s):
        methods = s.get("methods") or {}
        ok = "lm" in methods and "spsa-paper" in (s.get("methods_not_run") or [])
        return ok, f"methods kept: {sorted(methods)}; not run: {s.get('methods_not_run')}"

    for name, sigs in (("SIGTERM then SIGINT", [(signal.SIGTERM, 0), (signal.SIGINT, 0.05)]),):
        def fn(sigs=sigs):
            o = fresh("sig-compare")
            r = invoke_with_signals("compare", [*comp, "--output", o], r"SPSA, paper gains[^\r\n]*\| *(\d+)/2000",
                                    sigs, min_progress=10)
            return (r, *judge_stopped(r, o, summary="compare.json", keeps=comp_keeps))
        add("signal", f"compare: {name} during the second method", "handled if exit 130, compare.json status "
            "interrupted, the finished method (lm) kept and the one in flight listed as not run; else lost", fn)

    def descent_sig(sigs):
        def fn():
            o = fresh("sig-descent")
            args = [a for a in tiny["descent"] if a != "--quiet"]
            args[args.index("--iterations") + 1] = "200"
            r = invoke_with_signals("descent", [*args, "--output", o], r"fit_descent[^\r\n]*\|", sigs, wait_after=1.0)
            return (r, *judge_stopped(r, o, summary="descent.json"))
        return fn

    add("signal", "descent: SIGINT during the fit", "handled if exit 130 and descent.json says interrupted; "
        "else lost", descent_sig([(signal.SIGINT, 0)]))
    add("signal", "descent: SIGTERM during the fit", "as SIGINT", descent_sig([(signal.SIGTERM, 0)]))

    # --- 3. bad data ------------------------------------------------------------------------------
    baseline = {}

    def descent_base():
        if "descent" not in baseline:
            o = fresh("descent-clean")
            r = invoke("descent", [*tiny["descent"][:1], ds["clean"], *tiny["descent"][2:], "--output", o], timeout=300)
            s = _json(o / "descent.json")
            if r.rc != 0 or s is None:
                raise RuntimeError(f"the clean descent run failed: {r.err[-2000:]}")
            baseline["descent"] = descent_baseline(s)
        return baseline["descent"]

    def study_base():
        if "study" not in baseline:
            o = fresh("study-clean")
            r = invoke("run", ["--data", ds["clean"], "--truth", DATA.with_suffix(".truth.json"), *lm_study,
                               "--output", o], timeout=300)
            s = _json(o / "summary.json")
            if r.rc != 0 or s is None:
                raise RuntimeError(f"the clean study run failed: {r.err[-2000:]}")
            baseline["study"] = {"cd": s["effective_cd"]["estimate"]["median"]}
        return baseline["study"]

    truth = json.loads(DATA.with_suffix(".truth.json").read_text())["y0"]
    lm_study = ["--starts", "1", "--iterations", "0", "--polish", "10", "--quiet"]
    dz = ds_dir.name

    def data_case(name, key, *, names=(), warn=(), rule_extra="", with_study=False):
        path = ds[key]
        names = [str(path) if n == "FILE" else str(path.with_suffix(".json")) if n == "SIDECAR" else n for n in names]
        if with_study:
            def fn():
                base = study_base()
                o = fresh(f"study-{key}")
                r = invoke("run", ["--data", path, "--truth", DATA.with_suffix(".truth.json"), *lm_study,
                                   "--output", o], timeout=300)
                return (r, *judge_input(r, names=names, warn=warn, answer=study_answer(base, truth), fresh_out=o))
            cli = "run (1 start, Levenberg-Marquardt only)"
            answer = "C_d,eff within 1 % of the clean run's, Z0 within 3 m of the truth, cost < 1.5 x the realised floor"
        else:
            def fn():
                base = descent_base()
                o = fresh(f"descent-{key}")
                r = invoke("descent", [*tiny["descent"][:1], path, *tiny["descent"][2:], "--output", o], timeout=300)
                return (r, *judge_input(r, names=names, warn=warn, answer=descent_answer(base), fresh_out=o))
            cli = "descent"
            answer = "C_d,eff within 1 % and Z0 within 3 m of the clean file's fit, cost < 1.5 x the floor"
        rule = (f"{cli} on {dz}/{path.name}: clear if refused naming {names or ['the file']} before work; handled if "
                f"it ran and stderr names it ({list(warn)}) or the answer is right ({answer}); else silent")
        add("data", name, rule + rule_extra, fn)

    file_row = lambda c, r: ["FILE", f"'{c}'", f"row {r}"]  # noqa: E731
    data_case("one 1e308 cell (Z, row 51)", "cell_1e308", names=file_row("Z", 51), warn=["'Z'", "row 51"],
              with_study=True)
    data_case("one 500 m spike (Z, row 57)", "spike_500m", names=file_row("Z", 57), warn=["'Z'", "row 57"],
              with_study=True)
    data_case("a 60 m glitch on row 1 (Z)", "glitch_row1", names=file_row("Z", 1), warn=["'Z'", "row 1 ("],
              with_study=True)
    data_case("a 60 m glitch on row 1 (Z), descent", "glitch_row1", names=file_row("Z", 1), warn=["'Z'", "row 1 ("])
    data_case("inf cell (Z, row 51)", "cell_inf", names=["FILE", "Z", "row 51"])
    data_case("NaN cell (Xdot, row 31)", "cell_nan", names=["FILE", "Xdot", "row 31"])
    data_case("text cell (Xdot, row 31)", "cell_text", names=["FILE", "Xdot", "row 31"])
    data_case("empty time cell (row 31)", "cell_empty_t", names=["FILE", "'t'", "row 31"])
    data_case("positions in feet, labelled m", "feet", names=["FILE"], warn=["feet"])
    data_case("time in milliseconds", "time_ms", names=["FILE"], warn=["milliseconds"])
    data_case("Z positive up (altitude)", "z_up", names=["FILE"], warn=["positive up"])
    data_case("Zdot positive up", "zdot_up", names=["FILE"], warn=["positive up"])
    data_case("wind given as the 'from' direction", "wind_from", names=["FILE"], warn=["FROM"])
    data_case("dead channel (Zdot constant)", "dead_zdot", names=["FILE", "Zdot"], warn=["'Zdot'", "one value"])
    data_case("flight below the datum (Z + 1300 m)", "below_datum", names=["FILE"], warn=["below the datum"])
    data_case("2-row file", "rows_2", names=["FILE", "at least"])
    data_case("9-row file", "rows_9", names=["FILE", "at least"])
    data_case("unsorted times (rows 41, 42 swapped)", "unsorted", names=["FILE", "row 4"])
    data_case("duplicate time (row 42 repeats row 41)", "duplicate_time", names=["FILE", "row 42"])
    data_case("missing column (Ydot)", "missing_column", names=["FILE", "Ydot"])
    data_case("undeclared extra column (p)", "extra_column", names=["FILE", "'p'"])
    data_case("ragged row (row 61 has an extra field)", "ragged_row", names=["FILE", "row 61"])
    data_case("UTF-8 BOM CSV (Excel's CSV UTF-8)", "bom", names=["FILE"])
    data_case("UTF-16 CSV", "utf16", names=["FILE", "UTF-16"])
    data_case("Latin-1 CSV (a degree sign in row 31)", "latin1", names=["FILE", "UTF-8"])
    data_case("empty file (0 bytes)", "empty_file", names=["FILE"])
    data_case("binary garbage", "binary", names=["FILE"])
    data_case("file cut in the middle of a row", "truncated", names=["FILE"])
    data_case("sidecar: Z in ft", "sidecar_ft", names=["SIDECAR", "'Z'", "'ft'"])
    data_case("sidecar: 200,000-deep JSON", "sidecar_deep", names=["SIDECAR", "nested too deeply"])
    data_case("sidecar: UTF-16", "sidecar_utf16", names=["SIDECAR", "UTF-16"])
    data_case("sidecar missing", "sidecar_missing", names=["FILE", "sidecar"])
    for cli in ("run", "diagnose"):
        add("data", f"{cli}: 9-row file", f"{cli} on {dz}/rows_9.csv: clear if refused naming the file and 'at least'",
            refused(cli, [*tiny[cli][:1], ds["rows_9"], *tiny[cli][2:]], [ds["rows_9"], "at least"]))

    # the logger files (ingest)
    def log_case(name, key, names, warn=(), ran_ok=False):
        path = logs[key]
        names = [str(path) if n == "FILE" else n for n in names]

        def answer(r):
            o = Path(r.argv[r.argv.index("--output") + 1])
            s = _json(o / "ingest.json")
            ok = s is not None and (o / "flight.csv").is_file()
            return (ok and ran_ok), ("flight.csv and ingest.json written" if ok else "nothing written")
        add("log", name, f"ingest {path.name}: clear if refused naming {names}; handled if it ran "
            + ("and wrote the dataset (the expected result)" if ran_ok else "and names the problem") + "; else silent",
            refused("ingest", [path], names, warn=warn, answer=answer))

    log_case("log: UTF-8 BOM", "bom", ["FILE"], ran_ok=True)
    log_case("log: UTF-16", "utf16", ["FILE", "UTF-16"])
    log_case("log: empty file", "empty", ["FILE"])
    log_case("log: binary garbage", "binary", ["FILE"])
    log_case("log: header only", "header_only", ["FILE"])
    log_case("log: pad and boost only (no descent)", "first_200_rows", ["FILE"])
    log_case("log: a text cell (pressure, row 3000)", "text_cell", ["FILE", "pressure", "row 3000"])
    log_case("log: not an AltOS export, no --mapping", "not_altos", ["FILE", "mapping"])
    log_case("log: a 1e308 cell (pressure, row 3000)", "cell_1e308", ["FILE", "pressure", "row 3000"])
    add("log", "ingest: --mapping 100,000-deep JSON", "clear if refused naming --mapping and the file",
        refused("ingest", [LOG, "--mapping", js["mapping_deep.json"]], ["--mapping", js["mapping_deep.json"]]))
    add("log", "ingest: --window 5:1", "clear if refused naming --window",
        refused("ingest", [LOG, "--window", "5:1"], ["--window"]))
    add("log", "ingest: --site 100,0", "clear if refused naming --site",
        refused("ingest", [LOG, "--site", "100,0"], ["--site"]))
    add("log", "ingest: a 3 s window (too few samples)", "clear if refused naming the log and 'at least'",
        refused("ingest", [LOG, "--window", "20:23"], [LOG, "at least"]))
    add("log", "descent: a raw log with a 3 s window", "clear if refused naming the log and 'at least'",
        refused("descent", ["--data", LOG, "--window", "20:23", "--starts", "1", "--iterations", "5", "--quiet"],
                [LOG, "at least"]))

    # --- 4. bad options ----------------------------------------------------------------------------
    def opt(cli, name, args, names, rule=None, timeout=180.0):
        add("option", f"{cli}: {name}", rule or f"clear if refused naming {[str(n) for n in names]} within "
            f"{CLEAR_S:g} s, the output folder not created",
            refused(cli, [*tiny[cli], *args], names, timeout=timeout))

    opt("diagnose", "--profile nonsense", ["--profile", "nonsense"], ["--profile", "nonsense"])
    opt("run", "--seed -1", ["--seed", "-1"], ["--seed", "-1"])
    for cli in ("run", "compare", "diagnose"):
        opt(cli, "a 20-digit --seed", ["--seed", "1" + "0" * 19], ["--seed"])
    opt("run", "--starts 1000000000", ["--starts", "1000000000"], ["--starts"])
    opt("compare", "--lm-iterations 10^11", ["--lm-iterations", "100000000000"], ["--starts/--*-iterations", "memory"])
    opt("diagnose", "--starts 1000000000", ["--starts", "1000000000"], ["--starts"])
    opt("descent", "--starts 10^9 --iterations 10^9", ["--starts", "1000000000", "--iterations", "1000000000"],
        ["--starts"])
    opt("simulate_cli", "--duration 1e9 --rate 1e9", ["--duration", "1e9", "--rate", "1e9"], ["--duration", "--rate"])
    opt("simulate_cli", "--duration 1e6 --rate 1 (1,000,001 samples)", ["--duration", "1e6", "--rate", "1"],
        ["--duration", "--rate"])
    opt("simulate_cli", "--altitude 1e9", ["--altitude", "1e9"], ["--altitude"])
    opt("simulate_cli", "--duration nan", ["--duration", "nan"], ["--duration"])
    opt("simulate_cli", "--rate 0", ["--rate", "0"], ["--rate"])
    for what, key in (("UTF-16", "wind_utf16.csv"), ("binary garbage", "wind_binary.csv"),
                      ("unsorted times", "wind_unsorted.csv"), ("a text cell", "wind_text.csv")):
        opt("simulate_cli", f"--wind {what}", ["--wind", js[key]], ["--wind", js[key]])
    for cli, option in (("run", "--system"), ("compare", "--truth"), ("diagnose", "--atmosphere"),
                        ("diagnose", "--estimate"), ("descent", "--system"), ("simulate_cli", "--system"),
                        ("simulate_cli", "--atmosphere")):
        args = tiny[cli]
        if cli == "descent":  # its own --system replaces the tiny one
            args = [a for i, a in enumerate(args) if not (a == "--system" or (i and args[i - 1] == "--system"))]
        add("option", f"{cli}: {option} 200,000-deep JSON", f"clear if refused naming {option} and the file",
            refused(cli, [*args, option, js["deep.json"]], [option, js["deep.json"]]))
    add("option", "run: --truth UTF-16 JSON", "clear if refused naming --truth, the file and UTF-8",
        refused("run", [*tiny["run"], "--truth", js["utf16.json"]], ["--truth", js["utf16.json"], "UTF-8"]))
    add("option", "run: --system 64 MB JSON", "clear if refused naming --system and the file (an unknown entry)",
        refused("run", [*tiny["run"], "--system", js["huge.json"]], ["--system", js["huge.json"]]))
    opt("diagnose", "--estimate with a text value", ["--estimate", js["estimate_text.json"]], ["--estimate"])
    opt("diagnose", "--estimate with an unknown parameter", ["--estimate", js["estimate_unknown.json"]],
        ["--estimate", "nonsense"])
    opt("diagnose", "--add nonsense", ["--add", "nonsense"], ["--add", "nonsense"])
    opt("diagnose", "--candidates nonsense", ["--candidates", "nonsense"], ["--candidates", "nonsense"])
    opt("diagnose", "--effects a .txt file", ["--effects", js["effects.txt"]], ["--effects", js["effects.txt"]])
    opt("diagnose", "--effects with a syntax error", ["--effects", js["effects_syntax.py"]],
        ["--effects", js["effects_syntax.py"], "line 2"])
    opt("diagnose", "--effects that raises", ["--effects", js["effects_raises.py"]],
        ["--effects", js["effects_raises.py"], "boom"])
    opt("diagnose", "--effects defining no effect", ["--effects", js["effects_none.py"]],
        ["--effects", js["effects_none.py"]])
    opt("diagnose", "--effects missing file", ["--effects", tmp / "no_such.py"], ["--effects", tmp / "no_such.py"])
    opt("diagnose", "--max-effects -1", ["--max-effects", "-1"], ["--max-effects"])
    opt("run", "--channels X,Q", ["--channels", "X,Q"], ["--channels", "Q"])
    opt("run", "--chunk-size 0", ["--chunk-size", "0"], ["--chunk-size"])
    opt("run", "--iterations many", ["--iterations", "many"], ["--iterations", "many"])
    opt("run", "--data that does not exist", ["--data", tmp / "nothing.csv"], ["--data", tmp / "nothing.csv"])
    opt("compare", "--methods nonsense", ["--methods", "nonsense"], ["--methods", "nonsense"])
    opt("descent", "--window nonsense", ["--window", "nonsense"], ["--window"])
    add("option", "run: --resume a folder with no checkpoint", "clear if refused naming --resume and checkpoint",
        refused("run", ["--resume", afile.parent], ["--resume", "checkpoint"], use_out=False))
    return cases


# --- the table ---------------------------------------------------------------------------------


def short_cmd(argv, tmp: Path) -> str:
    parts = [("$TMP" + str(a)[len(str(tmp)):]) if str(a).startswith(str(tmp)) else
             str(a).replace(str(REPO) + "/", "") for a in argv[1:]]
    parts = ["python", *parts]
    s = " ".join(p if p and " " not in p else repr(p) for p in parts)
    return s if len(s) <= 220 else s[:217] + "..."


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=None, help="run only the classes whose group/name matches this regex "
                    "(no results written)")
    ap.add_argument("--keep", type=Path, default=None, help="make the files in this folder and keep it")
    args = ap.parse_args()
    t_all = time.perf_counter()
    if args.keep:
        shutil.rmtree(args.keep, ignore_errors=True)
        args.keep.mkdir(parents=True)
        tmp = args.keep.resolve()
    else:
        tmp = Path(tempfile.mkdtemp(prefix="h2_reliability_"))
    try:
        imp = invoke("run", ["--help"])
        global CLEAR_S
        CLEAR_S = round(imp.wall + 10.0, 1)  # importing, reading and checking the inputs; no fit fits in it
        cases = build_cases(tmp, args.only)
        rows = []
        for i, c in enumerate(cases, 1):
            t0 = time.perf_counter()
            try:
                r, outcome, why = c.run()
            except Exception as e:  # noqa: BLE001 - the benchmark's own failure is a row, not a crash
                r, outcome, why = Run([], None, "", f"{type(e).__name__}: {e}", time.perf_counter() - t0), "lost", \
                    f"the benchmark could not run this class: {type(e).__name__}: {e}"
            row = {"group": c.group, "class": c.name, "command": short_cmd(r.argv, tmp) if r.argv else "",
                   "outcome": outcome, "exit": r.rc, "seconds": round(r.wall, 2),
                   "seconds_to_error": round(r.wall, 2) if outcome == "clear" else None,
                   "signal_after_s": None if r.signal_s is None else round(r.signal_s, 2),
                   "message": error_line(r.err)[:300].replace(str(tmp), "$TMP"), "rule": c.rule.replace(str(tmp), "$TMP"),
                   "judged": why.replace(str(tmp), "$TMP"), "class_wall_s": round(time.perf_counter() - t0, 2)}
            rows.append(row)
            print(f"[{i}/{len(cases)}] {c.group}/{c.name}: {outcome} (exit {r.rc}, {r.wall:.1f} s) {why[:160]}",
                  flush=True)
            if outcome in ("lost", "silent", "unclear"):
                row["stderr_tail"] = r.err[-1500:].replace(str(tmp), "$TMP")
                print("    stderr: " + row["stderr_tail"].replace("\r", "\n").replace("\n", "\n    "), flush=True)
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    wall = time.perf_counter() - t_all
    counts = {k: sum(r["outcome"] == k for r in rows) for k in OUTCOMES}
    if args.only:
        print(counts, f"{wall:.0f} s")
        return
    res = {"machine": machine_info(), "command": "python benchmarks/reliability.py", "wall_s": round(wall, 1),
           "import_s": round(imp.wall, 2), "clear_within_s": CLEAR_S, "n_classes": len(rows), "counts": counts,
           "by_group": {g: {k: sum(r["outcome"] == k for r in rows if r["group"] == g) for k in OUTCOMES}
                        for g in dict.fromkeys(r["group"] for r in rows)},
           "rows": rows}
    m = res["machine"]
    md = ["# Reliability: the CLIs tried as a careless or hostile user would", "",
          f"`python benchmarks/reliability.py`, {m['date']}, commit {m.get('git_commit', '?')[:10]}, "
          f"{m['cpu_count']} CPUs (load {', '.join(f'{x:.1f}' for x in m['load_average_1_5_15'] or [])} at the end); "
          f"{len(rows)} classes in {wall / 60:.1f} min. Importing a CLI (`python -m parasim_jax.run --help`) took "
          f"{imp.wall:.1f} s.", "",
          "Outcomes (rules in `benchmarks/reliability.py`'s docstring, and per class below): **clear** -- refused "
          f"with exit 2 (or non-zero) naming the file/option/column/row, before any work (within {CLEAR_S:g} s, "
          "no output folder created); **handled** -- ran, and the answer is right or a warning names the problem "
          "(after a signal: exit 130 and the finished work kept); **lost** -- work done and not saved, a traceback "
          "or a timeout; **silent** -- ran with no warning and a wrong answer; **unclear** -- refused without "
          "naming what is wrong.", "",
          "| outcome | " + " | ".join(OUTCOMES) + " |", "|---|" + "---|" * len(OUTCOMES),
          "| all classes | " + " | ".join(str(counts[k]) for k in OUTCOMES) + " |"]
    for g, c in res["by_group"].items():
        md.append(f"| {g} | " + " | ".join(str(c[k]) for k in OUTCOMES) + " |")
    md += ["", "Goal: lost 0, silent 0, unclear 0.", "",
           "| group | class | outcome | exit | s | message (first line) | command |", "|---|---|---|---|---|---|---|"]
    esc = lambda s: str(s).replace("|", "\\|").replace("\n", " ")  # noqa: E731
    for r in rows:
        md.append(f"| {r['group']} | {esc(r['class'])} | **{r['outcome']}** | {r['exit']} | {r['seconds']:.1f} | "
                  f"{esc(r['message'][:160])} | `{esc(r['command'])}` |")
    problems = [r for r in rows if r["outcome"] in ("lost", "silent", "unclear")]
    md += ["", "## Problems (lost, silent, unclear)", ""]
    md += [f"- **{esc(r['group'])}/{esc(r['class'])}**: {r['outcome']} -- {esc(r['judged'])}" for r in problems] or ["none"]
    md += ["", "## The rule of each class and what was seen", ""]
    for r in rows:
        md.append(f"- **{esc(r['group'])}/{esc(r['class'])}** -- rule: {esc(r['rule'])}. Seen: {esc(r['judged'])}"
                  + (f" (signal {r['signal_after_s']:.1f} s after the start)" if r["signal_after_s"] else ""))
    write_results(RESULTS_DIR, "reliability", res, "\n".join(md) + "\n")


if __name__ == "__main__":
    main()
